"""Topology updates on the host (numpy): yielding, division over the short axis, wall remapping.

These edit the rings of a :class:`Tissue` between relaxations. Each returns what it did so the
caller can repack the device state (and only then: a step with no topology change reuses the
packed state).

Differences from VirtualLeaf, on purpose (see ../shared/MODEL.md, "defects"):
- a refused division changes nothing (VirtualLeaf still halves the target area);
- daughters keep every per-cell property (target length, length weight, type, wall stiffness,
  model fields); VirtualLeaf's new daughter is a ``new Cell()`` (src/GUI/cell.cpp
  ``Cell::DivideOverAxis``) given only the chemicals, type, boundary, half the target area and
  ``cellvec``, so its ``wall_stiffness`` is 1 (``CellBase::CellBase``);
- transporter amounts of a split wall are shared by length, so they are conserved.

Wall-element values at a division follow VirtualLeaf2021 in runs with the ``wall_elements``
effect (:mod:`jaxleaf.mechanics.division_elements`, its slip included); runs without it, whose
energy never reads them, split them as at yielding (:func:`_split_element_values`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..tissue.tissue import Tissue, Topology, long_axis, polygon_moments
from .division_elements import apply_division_rule


class DivisionResult(NamedTuple):
    parent: int
    daughter: int  # index of the new cell; the parent index is reused for the other daughter
    new_nodes: list


def _insert_after(ring: list, a: int, b: int, new: int) -> None:
    """Insert ``new`` between consecutive ring nodes ``a -> b``."""
    i = ring.index(a)
    if ring[(i + 1) % len(ring)] != b:
        raise AssertionError(f"{a}->{b} is not an element of ring {ring}")
    ring.insert(i + 1, new)


def _add_node(t: Tissue, xy) -> int:
    t.pos = np.vstack([t.pos, np.asarray(xy, float)[None]])
    t.node_fixed = np.append(t.node_fixed, False)
    t.node_sam = np.append(t.node_sam, False)
    t.colour = np.append(t.colour, np.int32(-1)).astype(np.int32)
    # A new node lies inside an element (yielding, a division's cut point) or inside the new
    # wall: never a wall break, so a split element stays in its wall.
    t.wall_break = np.append(t.wall_break, False)
    return len(t.pos) - 1


def edge_owners(t: Tissue) -> dict:
    """Directed element ``(a, b) -> cell`` map (:meth:`Tissue.edge_owners`), kept up to date by
    the edits here."""
    return t.edge_owners()


def _set_ring(t: Tissue, c: int, ring: list) -> None:
    """Replace (or append, for ``c == len(cells)``) ring ``c``, keeping the element map current."""
    e = edge_owners(t)
    if c < len(t.cells):
        old = t.cells[c]
        for i in range(len(old)):
            k = (old[i], old[(i + 1) % len(old)])
            if e.get(k) == c:
                del e[k]
        t.cells[c] = ring
    else:
        t.cells.append(ring)
    for i in range(len(ring)):
        e[(ring[i], ring[(i + 1) % len(ring)])] = c


def _element_owner_across(t: Tissue, topo, c: int, a: int, b: int):
    """Cell owning the element ``b -> a`` opposite to ``a -> b`` of cell ``c`` (-1 = outside)."""
    return edge_owners(t).get((b, a), -1)


def _split_element_values(t: Tissue, a: int, b: int, v: int) -> None:
    """Node ``v`` now splits the elements ``a -> b`` and ``b -> a``: carry their per-element
    values (``Tissue.elements``) to the halves. As VirtualLeaf2021 does at node insertion
    (src/GUI/node.cpp ``Node::splittWallElementsBetween`` / ``splitWallElements``,
    src/Library/wallelementinfo.cpp ``WallElementInfo::divide``): both halves keep the stiffness
    and share the base length in proportion to their lengths (NaN stays NaN).

    At a division's cut points VirtualLeaf2021 does otherwise (src/GUI/cell.cpp
    ``Cell::splittWallElementsBetween``); :func:`divide_cell` follows it in runs with the
    ``wall_elements`` effect (:mod:`jaxleaf.mechanics.division_elements`) and uses this split
    only in runs without it, where the values are carried but never read."""
    e = t.elements
    if not e:
        return
    la = float(np.hypot(*(t.pos[v] - t.pos[a])))
    lb = float(np.hypot(*(t.pos[b] - t.pos[v])))
    r = la / (la + lb) if la + lb > 0 else 0.5
    for p, q, f in ((a, b, r), (b, a, 1.0 - r)):
        val = e.pop((p, q), None)
        if val is not None:
            st, bl = val
            e[(p, v)] = (st, bl * f)
            e[(v, q)] = (st, bl * (1.0 - f))


def _insert_after_cell(t: Tissue, c: int, a: int, b: int, new: int) -> None:
    ring = list(t.cells[c])
    _insert_after(ring, a, b, new)
    _set_ring(t, c, ring)


def split_element(t: Tissue, c: int, a: int, b: int, xy, topo: Topology | None = None) -> int:
    """Insert a new node at ``xy`` on the element ``a -> b`` of cell ``c`` and on the opposite
    element of the neighbour (the outline follows automatically). Returns the new node index."""
    v = _split(t, c, a, b, xy)
    t.touch()
    return v


def _split(t: Tissue, c: int, a: int, b: int, xy) -> int:
    """:func:`split_element` without the topology refresh (yielding refreshes once at the end)."""
    nb = _element_owner_across(t, None, c, a, b)
    v = _add_node(t, xy)
    _insert_after_cell(t, c, a, b, v)
    if nb >= 0:
        _insert_after_cell(t, nb, b, a, v)
    _split_element_values(t, a, b, v)
    return v


def yield_walls(t: Tissue, threshold_length: float) -> list:
    """Yielding: every element longer than ``threshold_length`` whose two nodes are both free
    gets a midpoint node, inserted in every polygon owning it (both cells; the outline is
    derived). Returns the new node indices.

    An element touching a fixed node never yields, as in VirtualLeaf2021: the elements that
    ``Mesh::InsertNodes`` (src/GUI/mesh.h) splits are those queued by ``Mesh::DisplaceNodes``
    (src/GUI/mesh.cpp), which skips fixed nodes (``if (node.fixed) continue;``) and queues an
    element of a moved node only if its neighbour is free::

        if (!node.fixed) {
          if (old_l1 > par.yielding_threshold*Node::target_length && !cit->nb1->fixed) {
            node_insertion_queue.push( Edge(cit->nb1, &node) );
          }
          if (old_l2 > par.yielding_threshold*Node::target_length && !cit->nb2->fixed) {
            node_insertion_queue.push( Edge(&node, cit->nb2 ) );
          }

    (the device loop's yield test, :func:`jaxleaf.mechanics.loop.long_elements`, uses the same
    rule). Per-element values are carried to the halves (:func:`_split_element_values`).
    """
    topo = t.topology
    d = t.pos[topo.he_next] - t.pos[topo.he_node]
    free = ~t.node_fixed[topo.he_node] & ~t.node_fixed[topo.he_next]
    long = (np.hypot(d[:, 0], d[:, 1]) > threshold_length) & free
    once = (topo.he_twin < 0) | (np.arange(len(long)) < topo.he_twin)
    hs = np.nonzero(long & once)[0]
    new = []
    for h in hs:
        a, b, c = int(topo.he_node[h]), int(topo.he_next[h]), int(topo.he_cell[h])
        new.append(_split(t, c, a, b, (t.pos[a] + t.pos[b]) / 2))
    if new:
        t.touch()
    return new


def division_plan(p: np.ndarray):
    """Cut line of a polygon ``p (k, 2)``: through the centroid, perpendicular to the long axis.

    Returns ``(crossings, centroid, axis)`` where crossings is a list of ``(i, s)``: the line
    crosses element ``i -> i+1`` at fraction ``s`` in [0, 1).
    """
    a, cen, (mxx, mxy, myy) = polygon_moments(p)
    _, vx, vy = long_axis(mxx, mxy, myy)
    axis = np.array([vx, vy])
    s = (p - np.asarray(cen)) @ axis
    sn = np.roll(s, -1)
    side = s >= 0
    crossing = side != np.roll(side, -1)
    out = []
    for i in np.nonzero(crossing)[0]:
        frac = s[i] / (s[i] - sn[i])
        out.append((int(i), float(np.clip(frac, 0.0, 1.0))))
    return out, np.asarray(cen), axis


def _plan_cuts(t: Tissue, ring: list, crossings, threshold: float):
    """Cut points as ``("node", v)`` (reuse) or ``("split", (a, b, xy))``; None if degenerate."""
    k = len(ring)
    cuts = []
    for i, s in crossings:
        a, b = ring[i], ring[(i + 1) % k]
        if s <= threshold:
            cuts.append(("node", a))
        elif s >= 1 - threshold:
            cuts.append(("node", b))
        else:
            cuts.append(("split", (a, b, t.pos[a] + s * (t.pos[b] - t.pos[a]))))
    ends = [d if kind == "node" else None for kind, d in cuts]
    if ends[0] is not None and ends[0] == ends[1]:
        return None
    if ends[0] is not None and ends[1] is not None:
        ia, ib = ring.index(ends[0]), ring.index(ends[1])
        if (ia - ib) % k in (1, k - 1):
            return None  # the cut would run along an existing element
    return cuts


def _cut_is_clean(t: Tissue, ring: list, cuts) -> bool:
    """The straight new wall crosses no element of the cell and both daughters have positive
    area (checked on coordinates, before anything is changed)."""
    k = len(ring)
    pts, where, touch = [], [], set()
    for kind, d in cuts:
        if kind == "node":
            pts.append(t.pos[d])
            where.append((ring.index(d), None))
            touch.add(("n", d))
        else:
            a, b, xy = d
            pts.append(np.asarray(xy))
            where.append((ring.index(a), xy))
            touch.add(("e", a))
    pa, pb = pts

    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    for i in range(k):
        u, v = ring[i], ring[(i + 1) % k]
        if ("n", u) in touch or ("n", v) in touch or ("e", u) in touch:
            continue
        pu, pv = t.pos[u], t.pos[v]
        if (orient(pa, pb, pu) * orient(pa, pb, pv) < 0) and (
                orient(pu, pv, pa) * orient(pu, pv, pb) < 0):
            return False
    # Daughter areas: walk the ring from cut 0 to cut 1 and back along the wall.
    seq = []  # ring coordinates with split points inserted, and the positions of the cuts
    idx = {}
    for i in range(k):
        for j, (wi, xy) in enumerate(where):
            if wi == i and xy is None:
                idx[j] = len(seq)
        seq.append(t.pos[ring[i]])
        for j, (wi, xy) in enumerate(where):
            if wi == i and xy is not None:
                idx[j] = len(seq)
                seq.append(np.asarray(xy))
    n = len(seq)
    i0, i1 = idx[0], idx[1]
    for a_, b_ in ((i0, i1), (i1, i0)):
        poly = np.array([seq[(a_ + m) % n] for m in range((b_ - a_) % n + 1)])
        if len(poly) < 3:
            return False
        x, y = poly[:, 0] - poly[0, 0], poly[:, 1] - poly[0, 1]
        if 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) <= 0:
            return False
    return True


def divide_cell(t: Tissue, c: int, edge_rest_length: float, collapse_node_threshold: float = 0.05,
                elastic_limit: float | None = None):
    """Divide cell ``c`` over its shortest axis. Returns a :class:`DivisionResult`, or ``None`` when
    the division is refused (the cut does not cross exactly two elements, or would leave a
    degenerate daughter); a refused division changes nothing.

    The cut goes through the centroid perpendicular to the long axis. A cut point within
    ``collapse_node_threshold`` (a fraction of the element's length) of an existing node reuses
    that node; otherwise a new node splits the element, in the neighbour across it too. The new
    wall gets ``floor(d / L_T / 4 + 0.5)`` interior nodes (VirtualLeaf's rule). Both daughters get
    half the parent's target area and keep every other per-cell field; the daughter on the
    "ring start" side keeps index ``c``, the other gets index ``C`` (appended).

    Wall-element values (``Tissue.elements``): with ``elastic_limit`` (a run with the
    ``wall_elements`` effect, VirtualLeaf's ``elastic_limit``) the cut points' and the new wall's
    elements get VirtualLeaf2021's values, and the daughter VirtualLeaf creates loses those it
    takes over (:func:`jaxleaf.mechanics.division_elements.apply_division_rule`); without it
    (``None``, classic runs, whose energy does not read them) a split element's halves keep its
    stiffness and share its base length, as at yielding (:func:`_split_element_values`).
    """
    ring = list(t.cells[c])
    parent_ring, n_old = list(ring), len(t.pos)
    p = t.pos[ring]
    crossings, cen, axis = division_plan(p)
    if len(crossings) != 2:
        return None
    topo = None
    cuts = _plan_cuts(t, ring, crossings, collapse_node_threshold)
    if cuts is None or not _cut_is_clean(t, ring, cuts):
        # Reusing a node off the cut line can make the straight new wall leave a non-convex
        # cell; cut at the exact crossing points instead, and refuse if that fails too.
        cuts = _plan_cuts(t, ring, crossings, 0.0)
        if cuts is None or not _cut_is_clean(t, ring, cuts):
            return None
    ends = [d if kind == "node" else None for kind, d in cuts]
    # Commit: split elements (in this cell and its neighbours).
    new_nodes = []
    splits = [None, None]
    for j, (kind, d) in enumerate(cuts):
        if kind == "split":
            a, b, xy = d
            nb = _element_owner_across(t, topo, c, a, b)
            v = _add_node(t, xy)
            _insert_after_cell(t, c, a, b, v)
            if nb >= 0:
                _insert_after_cell(t, nb, b, a, v)
            if elastic_limit is None:
                _split_element_values(t, a, b, v)
            splits[j] = (a, b, nb)
            ends[j] = v
            new_nodes.append(v)
    A, B = ends
    ring = t.cells[c]
    ia, ib = ring.index(A), ring.index(B)
    n = len(ring)
    half1 = [ring[(ia + m) % n] for m in range((ib - ia) % n + 1)]  # A .. B
    half2 = [ring[(ib + m) % n] for m in range((ia - ib) % n + 1)]  # B .. A
    xa, xb = t.pos[A].copy(), t.pos[B].copy()
    dist = float(np.hypot(*(xb - xa)))
    n_int = int(np.floor(dist / edge_rest_length / 4 + 0.5))
    inner = [_add_node(t, xa + (xb - xa) * m / (n_int + 1)) for m in range(1, n_int + 1)]  # A -> B
    new_nodes += inner
    d1 = half1 + inner[::-1]  # A..B then back along the wall B -> A
    d2 = half2 + inner  # B..A then A -> B
    if len(d1) < 3 or len(d2) < 3:
        raise AssertionError("degenerate daughter after committed division")
    _set_ring(t, c, d1)
    _set_ring(t, len(t.cells), d2)
    if elastic_limit is not None:
        # VirtualLeaf finds the cut crossing its ring's closing element first
        # (Cell::DivideOverAxis starts from nodes.back()); its daughter takes the ring part
        # after its first cut: d1 (index c) when that is A, d2 otherwise.
        first = 1 if crossings[-1][0] == len(parent_ring) - 1 else 0
        daughter, this = (c, len(t.cells) - 1) if first == 0 else (len(t.cells) - 1, c)
        apply_division_rule(t, this, daughter, parent_ring, [ends[first], ends[1 - first]],
                            [splits[first], splits[1 - first]], n_old, elastic_limit)
    for name, arr in t.cell.items():
        t.cell[name] = np.append(arr, arr[c])
    t.cell["target_area"][c] /= 2
    t.cell["target_area"][-1] = t.cell["target_area"][c]
    t.chem = np.vstack([t.chem, t.chem[c : c + 1]])
    t.touch()
    return DivisionResult(parent=c, daughter=len(t.cells) - 1, new_nodes=new_nodes)


def _wall_lengths(topo: Topology, pos: np.ndarray) -> np.ndarray:
    """``(W,)`` wall lengths (sum over the side-0 elements)."""
    d = pos[topo.he_next] - pos[topo.he_node]
    ln = np.hypot(d[:, 0], d[:, 1]) * (topo.he_side == 0)
    return np.bincount(topo.he_wall, ln, minlength=len(topo.wall_keys))


def element_ancestors(old_topo: Topology, new_topo: Topology, parent_of) -> np.ndarray:
    """``(M_new,)`` the old half-edge each new half-edge lies on, ``-1`` for none (the elements
    of a division's new wall).

    Works from the two topologies alone (so a recorded history can be remapped afterwards): a
    topology change only inserts nodes into elements and adds walls between two daughters of one
    parent. So every new element not between two cells of the same parent runs along an old
    element ``a -> b`` of its cell's parent, split into a chain ``a -> v1 -> ... -> b`` of new
    nodes (index ``>=`` the old node count) whose links, oriented as the parent's ring, each start
    at a node once among the parent's descendants. Walking the chain back and forward to its old
    ends gives ``(a, b)``, looked up among the parent's old elements.
    """
    parent_of = np.asarray(parent_of, np.int64)
    n_old = len(old_topo.node_boundary)
    cell_p = parent_of[new_topo.he_cell]
    nb_p = np.where(new_topo.he_nb >= 0, parent_of[np.maximum(new_topo.he_nb, 0)], -1)
    along = cell_p != nb_p  # not an element of a new wall between two daughters
    u, w = new_topo.he_node, new_topo.he_next
    a, b = u.copy(), w.copy()
    hs = np.nonzero(along & ((u >= n_old) | (w >= n_old)))[0]
    if hs.size:
        hu = np.nonzero(along & (u >= n_old))[0]
        hw = np.nonzero(along & (w >= n_old))[0]
        start = dict(zip(zip(cell_p[hu].tolist(), u[hu].tolist()), hu.tolist()))
        end = dict(zip(zip(cell_p[hw].tolist(), w[hw].tolist()), hw.tolist()))
        for h in hs.tolist():
            p = int(cell_p[h])
            x, guard = int(u[h]), 0
            while x >= n_old and guard <= len(u):
                g = end.get((p, x))
                x = int(u[g]) if g is not None else -1
                guard += 1
            y, guard = int(w[h]), 0
            while y >= n_old and guard <= len(u):
                g = start.get((p, y))
                y = int(w[g]) if g is not None else -1
                guard += 1
            a[h], b[h] = x, y
    N = max(n_old, 1)
    okey = old_topo.he_node * N + old_topo.he_next
    order = np.argsort(okey, kind="stable")
    skey = okey[order]
    valid = along & (a >= 0) & (b >= 0) & (a < n_old) & (b < n_old)
    q = np.where(valid, a * N + b, -1)
    out = np.full(len(u), -1, np.int64)
    if len(skey):
        i = np.minimum(np.searchsorted(skey, q), len(skey) - 1)
        j = order[i]
        hit = valid & (skey[i] == q) & (old_topo.he_cell[j] == cell_p)
        out[hit] = j[hit]
    return out


def wall_ancestry(old_topo: Topology, new_topo: Topology, new_pos: np.ndarray,
                  parent_of) -> list:
    """How the walls after a topology change descend from the walls before it.

    Returns, per new wall (``new_topo.wall_keys`` order), a list of ``(old wall, flip,
    fraction)``: the new wall holds ``fraction`` of that old wall's amounts, with its sides
    swapped when ``flip`` (the new wall's first cell descends from the old wall's second cell).
    An old wall's amounts are shared among the new walls lying on it in proportion to the length
    that lies on it, so amounts are conserved; a new wall between two daughters of one parent (a
    division's new wall) descends from nothing and starts empty. Walls are followed by identity
    (:func:`element_ancestors`), so two walls of the same cell pair (separate contacts, or split
    at a break node, :attr:`jaxleaf.tissue.tissue.Tissue.wall_break`) keep their own amounts.
    """
    anc = element_ancestors(old_topo, new_topo, parent_of)
    W = len(new_topo.wall_keys)
    s0 = (new_topo.he_side == 0) & (anc >= 0)
    new_len = _wall_lengths(new_topo, new_pos)
    src_w = new_topo.he_wall[s0]
    src_old = old_topo.he_wall[anc[s0]]
    src_flip = old_topo.he_side[anc[s0]] != 0
    # (new wall, old wall, flip) groups; a wall on one old wall (the rule) takes its own length.
    groups = {}
    for h, (w, j, f) in enumerate(zip(src_w.tolist(), src_old.tolist(), src_flip.tolist())):
        groups.setdefault(w, {}).setdefault((j, f), []).append(h)
    d = new_pos[new_topo.he_next] - new_pos[new_topo.he_node]
    seg = np.hypot(d[:, 0], d[:, 1])[s0]
    share = {}
    for w in range(W):
        g = groups.get(w)
        if not g:
            continue
        if len(g) == 1:
            share[w] = [(j, f, float(new_len[w])) for (j, f) in g]
        else:
            share[w] = [(j, f, float(np.sum(seg[hs]))) for (j, f), hs in g.items()]
    total = {}
    for w in range(W):
        for j, _, ln in share.get(w, ()):
            total[j] = total.get(j, 0.0) + ln
    out = [[] for _ in range(W)]
    for w in range(W):
        for j, f, ln in share.get(w, ()):
            out[w].append((j, f, ln / (total[j] or 1.0)))
    return out


def split_reference_areas(t: Tissue, divisions: list) -> None:
    """After host divisions (``DivisionResult`` list, in order): split each parent's dilution
    reference area (:attr:`Tissue.ref_area`) between parent and daughter in proportion to their
    current areas, so the amounts ``c * area`` are shared as the cell's geometry is. Nothing to do
    when the tissue has no reference areas; raises ValueError when they do not match the cells."""
    if t.ref_area is None:
        return
    if len(t.ref_area) + len(divisions) != t.n_cells:
        raise ValueError(f"split_reference_areas: {len(divisions)} divisions of "
                         f"{len(t.ref_area)} cells do not give the tissue's {t.n_cells} cells "
                         "(dilution reference areas lost)")
    ref = list(t.ref_area)
    areas = t.areas()
    for d in divisions:
        p, q = d.parent, d.daughter
        tot = areas[p] + areas[q]
        r = ref[p]
        ref[p] = r * areas[p] / tot
        ref.append(r * areas[q] / tot)
    t.ref_area = np.asarray(ref)


def remap_wall_state(t: Tissue, old_topo: Topology, old_pos: np.ndarray, old_state: dict,
                     old_type: dict, parent_of: np.ndarray) -> None:
    """Carry wall-side amounts and wall types across a topology change, wall by wall.

    ``parent_of[c]`` is the pre-change index of new cell ``c`` (itself for unchanged cells). Each
    old wall's amounts are shared among the new walls lying on it in proportion to length, so
    amounts are conserved; a new wall between two daughters of the same parent starts at zero;
    a new wall takes the type of the old wall it lies on (:func:`wall_ancestry`). Side order
    follows each wall's key (side 0 = first cell of the key).
    """
    nw = t.n_wall_chem
    topo = t.topology
    new_keys = topo.wall_keys
    if nw == 0 and not old_type:
        t.wall_state, t.wall_type = {}, {}
        return
    old_keys = old_topo.wall_keys
    state, wtype = {}, {}
    for w, parts in enumerate(wall_ancestry(old_topo, topo, t.pos, parent_of)):
        key = new_keys[w]
        if nw:
            got = [(np.asarray(old_state[old_keys[j]]), flip, frac) for j, flip, frac in parts
                   if old_keys[j] in old_state]
            v = None
            for src, flip, frac in got:  # one part (the rule): no sum, so no rounding added
                x = (src * frac)[::-1] if flip else src * frac
                v = x if v is None else v + x
            state[key] = np.zeros((2, nw)) if v is None else v
        typed = [(frac, old_type[old_keys[j]]) for j, _, frac in parts if old_keys[j] in old_type]
        if typed:
            wtype[key] = max(typed, key=lambda x: x[0])[1]
    t.wall_state, t.wall_type = state, wtype
