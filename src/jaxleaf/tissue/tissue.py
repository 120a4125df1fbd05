"""The tissue: host-side topology (numpy, growable) and its derived tables.

Representation (why ordered rings): a cell is an ordered, counter-clockwise ring of node indices
(``Tissue.cells[c]``). Rings are what VirtualLeaf's files store, what division and yielding edit
(insert a node into a ring, split a ring in two), and what a user reads. Everything the kernels
need -- directed wall elements ("half-edges", one per cell corner), their twins, the margin, walls
between pairs of cells, node-to-corner tables -- is *derived* from the rings by vectorised numpy in
:func:`derive_topology`, and packed into fixed-capacity device arrays by
:mod:`jaxleaf.tissue.packing`. So the host object is the single source of truth, and the device
state is a pure function of it.

Conventions
- y up, rings counter-clockwise, signed areas positive.
- Outside of the tissue: cell index ``-1`` (in snapshots, walls, LeafML).
- A *wall* is a maximal run of consecutive wall elements of one cell that border the same
  neighbour (another cell or the outside) and pass no *wall break* node
  (``Tissue.wall_break``). It is identified by the key ``(c1, c2, k)`` with ``c1 < c2`` for
  internal walls and ``(c, -1, k)`` for margin walls; ``k`` numbers the several walls between the
  same pair (separate stretches of contact, or stretches split at a break). Side 0 of a wall is
  ``c1``'s membrane, side 1 ``c2``'s.
- Wall breaks: VirtualLeaf's walls are objects with their own end nodes (src/Library/wallbase.h
  ``WallBase``: ``Node *n1, *n2``, ``CellBase *c1, *c2``), built one per ``<wall>`` of a file
  from its ``n1``, ``n2``, ``c1``, ``c2`` (src/GUI/qtxmlwrite.cpp ``Mesh::XMLReadWalls``), so
  two walls of the same cell pair may meet at a node that is no junction. VirtualLeaf2021's own
  files have such walls (data/leaves/pathogen_infection.xml: walls 12 and 108 between cells 3
  and 42 meet at node 137; area_proof.xml gives each of its lone cell's 7 margin elements its
  own wall; stiffness.xml, tissue_layout_infect.xml, grid.xml have more). jaxleaf keeps them
  by flagging such a node (``wall_break[n] = True``): every run through it ends there, on both
  sides. A flag on a junction changes nothing (walls end there anyway); a new node
  (yielding, division) is never a break, so a split element stays in its wall.
- Wall-side chemicals (transporters) are stored per wall key as an array ``(2, n_wall_chem)``
  (amounts per membrane side) and carried across topology changes by key (see mechanics.topology).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from ..errors import TissueError as TissueError

# Wall types (VirtualLeaf: normal, aux_source, aux_sink).
WALL_NORMAL, WALL_SOURCE, WALL_SINK = 0, 1, 2
WALL_TYPE_NAMES = ("normal", "aux_source", "aux_sink")

# Per-cell float fields every tissue carries; models may add more via ``cell_fields``.
# ``wall_stiffness``: VirtualLeaf2021's ``CellBase::wall_stiffness`` (src/Library/cellbase.h),
# the factor on the cell's wall springs (jaxleaf.mechanics.energy).
CELL_FLOAT_FIELDS = ("target_area", "target_length", "lambda_length", "wall_stiffness")
CELL_INT_FIELDS = ("cell_type",)


class Topology(NamedTuple):
    """Tables derived from the rings (all numpy, host side).

    Shapes: M = number of half-edges (cell corners), W = number of walls.
    """

    he_node: np.ndarray  # (M,) node at the corner; the element runs he_node -> he_next
    he_next: np.ndarray  # (M,) next node in the ring (CCW)
    he_prev: np.ndarray  # (M,) previous node in the ring
    he_cell: np.ndarray  # (M,) owning cell
    he_nexti: np.ndarray  # (M,) index of the next half-edge in the same ring
    he_previ: np.ndarray  # (M,) index of the previous half-edge in the same ring
    he_twin: np.ndarray  # (M,) index of the opposite half-edge, -1 on the margin
    he_nb: np.ndarray  # (M,) cell across the element, -1 = outside
    he_wall: np.ndarray  # (M,) wall id of the element (both sides point to the same wall)
    he_side: np.ndarray  # (M,) 0 if he_cell is the wall's c1, 1 if it is c2
    offsets: np.ndarray  # (C+1,) ring offsets into the half-edge arrays
    node_boundary: np.ndarray  # (N,) bool: node lies on the outline
    wall_cells: np.ndarray  # (W, 2) int, -1 = outside
    wall_nodes: np.ndarray  # (W, 2) junction nodes, in c1's CCW order
    wall_keys: list  # W keys (c1, c2, k)
    outline: np.ndarray  # (B,) outline nodes in CCW order (tissue boundary polygon)


@dataclasses.dataclass
class Tissue:
    """A polygonal plant tissue (host side, numpy).

    Attributes:
        pos: ``(N, 2)`` float64 node positions (VirtualLeaf length units).
        node_fixed: ``(N,)`` bool, fixed nodes never move.
        node_sam: ``(N,)`` bool, VirtualLeaf's "sam" flag (kept for round trips).
        cells: list of C rings, each a list of node indices, counter-clockwise.
        cell: dict of per-cell arrays ``(C,)``: at least ``target_area``, ``target_length``,
            ``lambda_length``, ``wall_stiffness`` (float; the last VirtualLeaf2021's per-cell
            factor on the springs of the cell's wall elements, default 1, >= 0) and
            ``cell_type`` (int); models add their own.
        chem: ``(C, n_chem)`` per-cell chemicals (concentrations by default).
        chem_names: names of the cell chemicals.
        wall_chem_names: names of the wall-side chemicals (transporters).
        wall_state: dict wall key -> ``(2, n_wall_chem)`` per-side amounts.
        wall_type: dict wall key -> wall type (WALL_NORMAL, WALL_SOURCE, WALL_SINK).
        base_area: VirtualLeaf's base area; division at ``rel_cell_div_threshold * base_area``.
        time, step: simulated time and growth step.
        wall_break: ``(N,)`` bool, nodes where walls end although the neighbour does not change
            (see the module docstring); all ``False`` by default, which gives the walls of a
            tissue without breaks (a wall = a maximal run of one neighbour).
        elements: dict directed wall element ``(a, b)`` (consecutive nodes of one cell's ring)
            -> ``(stiffness, base_length)``, VirtualLeaf2021's per-element ``WallElement``
            (src/Library/wallelement.h: both start as NaN, "unset"); a missing element is ``(nan,
            nan)``. Used by the ``wall_elements`` energy term (:mod:`jaxleaf.mechanics.energy`);
            :meth:`element_arrays` gives them in half-edge order.
        ref_area: ``(C,)`` each cell's area when its concentrations were last set, the reference
            of the chemistry's dilution by growth (set by ``Chemistry.bind``, updated by every
            solve, split between daughters at divisions by
            :func:`jaxleaf.mechanics.topology.split_reference_areas`);
            ``None`` when no chemistry with dilution has been bound. Not stored in snapshots
            (a checkpoint keeps it in its ``extra``).
    """

    pos: np.ndarray
    cells: list
    node_fixed: np.ndarray = None
    node_sam: np.ndarray = None
    cell: dict = None
    chem: np.ndarray = None
    chem_names: tuple = ()
    wall_chem_names: tuple = ()
    wall_state: dict = None
    wall_type: dict = None
    base_area: float = 0.0
    time: float = 0.0
    step: int = 0
    colour: np.ndarray = None  # (N,) node colours for the checkerboard sweep (-1 = none yet)
    elements: dict = None  # (a, b) -> (stiffness, base_length) per directed wall element
    wall_break: np.ndarray = None  # (N,) bool: walls end at this node (VirtualLeaf wall ends)
    ref_area: np.ndarray = None  # (C,) dilution reference areas (None: not set), see below
    _topo: Topology = dataclasses.field(default=None, repr=False, compare=False)
    _edges: dict = dataclasses.field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.pos = np.asarray(self.pos, dtype=np.float64).reshape(-1, 2)
        self.cells = [list(map(int, r)) for r in self.cells]
        n, c = len(self.pos), len(self.cells)
        if self.node_fixed is None:
            self.node_fixed = np.zeros(n, bool)
        if self.node_sam is None:
            self.node_sam = np.zeros(n, bool)
        self.node_fixed = np.asarray(self.node_fixed, bool)
        self.node_sam = np.asarray(self.node_sam, bool)
        cell = dict(self.cell or {})
        areas = None
        for f in CELL_FLOAT_FIELDS:
            if f not in cell:
                if f == "target_area":
                    areas = self.areas()
                    cell[f] = areas.copy()
                elif f == "target_length":
                    cell[f] = np.full(c, 60.0)
                elif f == "wall_stiffness":  # VirtualLeaf2021's default (CellBase::CellBase)
                    cell[f] = np.ones(c)
                else:
                    cell[f] = np.zeros(c)
            cell[f] = np.asarray(cell[f], np.float64)
        for f in CELL_INT_FIELDS:
            cell[f] = np.asarray(cell.get(f, np.zeros(c, np.int32)), np.int32)
        self.cell = cell
        if self.chem is None:
            self.chem = np.zeros((c, len(self.chem_names)))
        self.chem = np.asarray(self.chem, np.float64).reshape(c, -1)
        self.chem_names = (tuple(self.chem_names)
                           or tuple(f"c{i}" for i in range(self.chem.shape[1])))
        self.wall_chem_names = tuple(self.wall_chem_names)
        self.wall_state = dict(self.wall_state or {})
        self.wall_type = dict(self.wall_type or {})
        if self.base_area <= 0 and c:
            self.base_area = float(np.mean(self.areas()))
        if self.colour is None or len(self.colour) != n:
            self.colour = np.full(n, -1, np.int32)
        self.elements = {(int(a), int(b)): (float(v[0]), float(v[1]))
                         for (a, b), v in (self.elements or {}).items()}
        if self.wall_break is None:
            self.wall_break = np.zeros(n, bool)
        self.wall_break = np.asarray(self.wall_break, bool).reshape(-1)
        if self.ref_area is not None:
            self.ref_area = np.asarray(self.ref_area, np.float64).reshape(-1)

    # ----------------------------------------------------------------- basic sizes
    @property
    def n_nodes(self) -> int:
        return len(self.pos)

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    @property
    def n_chem(self) -> int:
        return self.chem.shape[1]

    @property
    def n_wall_chem(self) -> int:
        return len(self.wall_chem_names)

    def copy(self) -> Tissue:
        return Tissue(
            pos=self.pos.copy(),
            cells=[list(r) for r in self.cells],
            node_fixed=self.node_fixed.copy(),
            node_sam=self.node_sam.copy(),
            cell={k: v.copy() for k, v in self.cell.items()},
            chem=self.chem.copy(),
            chem_names=self.chem_names,
            wall_chem_names=self.wall_chem_names,
            wall_state={k: v.copy() for k, v in self.wall_state.items()},
            wall_type=dict(self.wall_type),
            base_area=self.base_area,
            time=self.time,
            step=self.step,
            colour=self.colour.copy(),
            elements=dict(self.elements),
            wall_break=self.wall_break.copy(),
            ref_area=None if self.ref_area is None else self.ref_area.copy(),
        )

    def touch(self, edges: bool = False) -> None:
        """Invalidate derived tables after a topology edit. The element map kept by
        :mod:`jaxleaf.mechanics.topology` edits is reset too when ``edges`` (after editing rings by
        hand)."""
        self._topo = None
        if edges:
            self._edges = None

    @property
    def topology(self) -> Topology:
        if self._topo is None:
            self._topo = derive_topology(self.cells, self.n_nodes, self.wall_break)
        return self._topo

    def set_topology(self, topo: Topology) -> None:
        """Use ``topo`` (derived from these rings elsewhere, e.g. read and checked by
        :func:`jaxleaf.io.snapshot.load`) instead of deriving it again."""
        self._topo = topo

    def edge_owners(self) -> dict:
        """Directed element ``(a, b) -> cell`` map, built once and kept up to date by the ring
        edits of :mod:`jaxleaf.mechanics.topology` (rebuilding the full topology after every
        single division would cost O(tissue) each); reset by ``touch(edges=True)``."""
        if self._edges is None:
            e = {}
            for c, r in enumerate(self.cells):
                for i in range(len(r)):
                    e[(r[i], r[(i + 1) % len(r)])] = c
            self._edges = e
        return self._edges

    # ----------------------------------------------------------------- geometry (host)
    def polygons(self) -> list:
        """List of C ``(k, 2)`` arrays, the cells' vertices counter-clockwise."""
        return [self.pos[r] for r in self.cells]

    def areas(self) -> np.ndarray:
        """``(C,)`` signed polygon areas (positive for CCW rings), relative to each cell's first
        node for round-off."""
        C = len(self.cells)
        if C == 0:
            return np.zeros(0)
        lens = np.fromiter((len(r) for r in self.cells), np.int64, C)
        node = np.fromiter((i for r in self.cells for i in r), np.int64, int(lens.sum()))
        cell = np.repeat(np.arange(C), lens)
        start = np.repeat(np.cumsum(lens) - lens, lens)
        nxt = node[start + (np.arange(len(node)) - start + 1) % np.repeat(lens, lens)]
        o = self.pos[node[start]]
        p, q = self.pos[node] - o, self.pos[nxt] - o
        return 0.5 * np.bincount(cell, p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1], minlength=C)

    def wall_chem_array(self) -> np.ndarray:
        """``(W, 2, n_wall_chem)`` wall-side amounts in the order of ``topology.wall_keys``."""
        keys = self.topology.wall_keys
        out = np.zeros((len(keys), 2, self.n_wall_chem))
        for w, k in enumerate(keys):
            v = self.wall_state.get(k)
            if v is not None:
                out[w] = v
        return out

    def element_arrays(self):
        """``(stiffness, base_length)``, each ``(M,)`` float64 in half-edge order (element
        ``he_node -> he_next`` of ``he_cell``); NaN where unset (see ``elements``)."""
        return element_values(self.elements, self.topology, self.n_nodes)

    def set_element_arrays(self, stiffness, base_length) -> None:
        """Set ``elements`` from ``(M,)`` arrays in half-edge order (elements with both values
        NaN are left out: they are the default)."""
        topo = self.topology
        stiffness = np.asarray(stiffness, np.float64)
        base_length = np.asarray(base_length, np.float64)
        keep = ~(np.isnan(stiffness) & np.isnan(base_length))
        self.elements = {(a, b): (s, bl) for a, b, s, bl in zip(
            topo.he_node[keep].tolist(), topo.he_next[keep].tolist(),
            stiffness[keep].tolist(), base_length[keep].tolist())}

    def wall_type_array(self) -> np.ndarray:
        keys = self.topology.wall_keys
        return np.array([self.wall_type.get(k, WALL_NORMAL) for k in keys], np.int32)

    def validate(self) -> None:
        """Check every invariant; raise :class:`TissueError` naming the first violation."""
        from .validate import validate

        validate(self)


def element_values(elements: dict, topo: Topology, n_nodes: int):
    """``(stiffness, base_length)`` ``(M,)`` of ``Tissue.elements`` in ``topo``'s half-edge
    order, NaN where an element has no entry."""
    M = len(topo.he_node)
    stiff, base = np.full(M, np.nan), np.full(M, np.nan)
    if elements and M:
        N = max(n_nodes, 1)
        keys = np.fromiter((a * N + b for a, b in elements), np.int64, len(elements))
        vals = np.array(list(elements.values()), np.float64).reshape(-1, 2)
        o = np.argsort(keys)
        keys, vals = keys[o], vals[o]
        hk = topo.he_node * N + topo.he_next
        i = np.minimum(np.searchsorted(keys, hk), len(keys) - 1)
        hit = keys[i] == hk
        stiff[hit], base[hit] = vals[i[hit], 0], vals[i[hit], 1]
    return stiff, base


def derive_topology(cells: list, n_nodes: int, wall_break=None) -> Topology:
    """Derive half-edges, twins, margin, walls and outline from CCW rings (vectorised numpy).

    ``wall_break`` (optional ``(n_nodes,)`` bool, :attr:`Tissue.wall_break`): nodes where a wall
    ends even though the neighbour does not change; ``None`` or all ``False`` gives the walls as
    maximal runs of one neighbour.

    Raises TissueError when an element is used twice in the same direction (two cells claiming the
    same directed element means overlapping or wrongly oriented polygons).
    """
    lens = np.fromiter((len(r) for r in cells), np.int64, len(cells))
    C = len(cells)
    offsets = np.zeros(C + 1, np.int64)
    np.cumsum(lens, out=offsets[1:])
    M = int(offsets[-1])
    he_node = np.fromiter((i for r in cells for i in r), np.int64, M)
    he_cell = np.repeat(np.arange(C), lens)
    idx = np.arange(M)
    start = offsets[he_cell]
    local = idx - start
    ln = lens[he_cell]
    he_nexti = start + (local + 1) % ln
    he_previ = start + (local - 1) % ln
    he_next = he_node[he_nexti]
    he_prev = he_node[he_previ]

    # Twins: the element a->b of one cell is b->a of its neighbour.
    N = max(n_nodes, 1)
    key = he_node * N + he_next
    order = np.argsort(key, kind="stable")
    skey = key[order]
    dup = np.nonzero(skey[1:] == skey[:-1])[0]
    if dup.size:
        h = order[dup[0]]
        raise TissueError(
            f"element {he_node[h]}->{he_next[h]} is used in the same direction by cells "
            f"{he_cell[order[dup[0]]]} and {he_cell[order[dup[0] + 1]]} "
            "(overlap or wrong orientation)"
        )
    rkey = he_next * N + he_node
    pos = np.searchsorted(skey, rkey)
    pos = np.minimum(pos, M - 1) if M else pos
    found = (skey[pos] == rkey) if M else np.zeros(0, bool)
    he_twin = np.where(found, order[pos] if M else pos, -1)
    he_nb = np.where(he_twin >= 0, he_cell[np.maximum(he_twin, 0)], -1)

    margin = he_twin < 0
    node_boundary = np.zeros(n_nodes, bool)
    node_boundary[he_node[margin]] = True

    # Walls: maximal cyclic runs of equal neighbour along each ring, cut at break nodes (both
    # sides of a wall cut at the same node, so their runs stay twins).
    run_start = he_nb != he_nb[he_previ]
    if wall_break is not None and M:
        wb = np.asarray(wall_break, bool)
        if wb.shape != (n_nodes,):
            raise TissueError(f"wall_break has shape {wb.shape}, expected ({n_nodes},)")
        run_start = run_start | wb[he_node]
    has_start = np.zeros(C, bool)
    np.logical_or.at(has_start, he_cell, run_start)
    run_start = run_start | (~has_start[he_cell] & (local == 0))
    csum = np.cumsum(run_start) - 1
    first_local = np.full(C, np.iinfo(np.int64).max)
    np.minimum.at(first_local, he_cell[run_start], local[run_start])
    last_run = csum[np.maximum(offsets[1:] - 1, 0)] if M else np.zeros(C, np.int64)
    run_id = np.where(local < first_local[he_cell], last_run[he_cell], csum)
    n_runs = int(run_start.sum())
    run_cell = he_cell[run_start]
    run_nb = he_nb[run_start]
    run_first_he = idx[run_start]
    run_last_he = np.empty(n_runs, np.int64)
    is_last = run_start[he_nexti]
    run_last_he[run_id[is_last]] = idx[is_last]
    side0 = (run_nb < 0) | (run_cell < run_nb)
    # Number the walls (side-0 runs) and give them keys; k counts repeats of a cell pair.
    w_of_run = np.full(n_runs, -1, np.int64)
    s0 = np.nonzero(side0)[0]
    w_of_run[s0] = np.arange(len(s0))
    keys, seen = [], {}
    for r in s0:
        pair = (int(run_cell[r]), int(run_nb[r]))
        k = seen.get(pair, 0)
        seen[pair] = k + 1
        keys.append((pair[0], pair[1], k))
    wall_cells = (np.stack([run_cell[s0], run_nb[s0]], axis=1) if len(s0)
                  else np.zeros((0, 2), np.int64))
    wall_nodes = (
        np.stack([he_node[run_first_he[s0]], he_next[run_last_he[s0]]], axis=1)
        if len(s0)
        else np.zeros((0, 2), np.int64)
    )
    he_wall = w_of_run[run_id]
    he_side = np.zeros(M, np.int8)
    # Side-1 half-edges take their twin's wall id.
    s1 = he_wall < 0
    he_wall[s1] = he_wall[he_twin[s1]]
    he_side[s1] = 1

    # Outline: chain the margin elements (CCW, as the cells run).
    mh = np.nonzero(margin)[0]
    outline = np.zeros(0, np.int64)
    if mh.size:
        nxt = {int(he_node[h]): int(he_next[h]) for h in mh}
        start_node = int(he_node[mh[0]])
        out = [start_node]
        cur = nxt[start_node]
        guard = 0
        while cur != start_node and guard <= len(mh):
            out.append(cur)
            cur = nxt.get(cur, start_node)
            guard += 1
        outline = np.asarray(out, np.int64)

    return Topology(
        he_node=he_node,
        he_next=he_next,
        he_prev=he_prev,
        he_cell=he_cell,
        he_nexti=he_nexti,
        he_previ=he_previ,
        he_twin=he_twin,
        he_nb=he_nb,
        he_wall=he_wall,
        he_side=he_side,
        offsets=offsets,
        node_boundary=node_boundary,
        wall_cells=wall_cells,
        wall_nodes=wall_nodes,
        wall_keys=keys,
        outline=outline,
    )


def junction_nodes(topo: Topology, n_nodes: int) -> np.ndarray:
    """``(n_nodes,)`` bool: nodes where the neighbour changes along some ring, i.e. where walls
    end without a break (three cells meet, or two cells and the outside). A break flag
    (:attr:`Tissue.wall_break`) matters only on the other nodes."""
    out = np.zeros(n_nodes, bool)
    change = topo.he_nb != topo.he_nb[topo.he_previ]
    out[topo.he_node[change]] = True
    return out


def polygon_moments(p: np.ndarray):
    """Area, centroid and central second moments of a CCW polygon ``(k, 2)`` (numpy).

    Green's theorem, computed relative to the first vertex for round-off. Returns
    ``(a, (cx, cy), (mxx, mxy, myy))`` with ``mxx = integral (x - cx)^2 dA`` etc.
    """
    o = p[0]
    q = p - o
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    a = cr.sum() / 2
    sx = ((x + xn) * cr).sum() / 6
    sy = ((y + yn) * cr).sum() / 6
    ixx = ((x * x + x * xn + xn * xn) * cr).sum() / 12
    iyy = ((y * y + y * yn + yn * yn) * cr).sum() / 12
    ixy = ((x * yn + 2 * x * y + 2 * xn * yn + xn * y) * cr).sum() / 24
    cx, cy = sx / a, sy / a
    mxx = ixx - a * cx * cx
    myy = iyy - a * cy * cy
    mxy = ixy - a * cx * cy
    return a, (cx + o[0], cy + o[1]), (mxx, mxy, myy)


def long_axis(mxx, mxy, myy, xp=np):
    """Larger eigenvalue and its unit eigenvector of the symmetric 2x2 ``[[mxx, mxy], [mxy, myy]]``.

    Closed form; for an isotropic matrix (``mxy = 0``, ``mxx = myy``) the axis is (1, 0). Works on
    numpy or jax.numpy arrays (``xp``); the double ``where`` keeps gradients finite there.
    """
    half_tr = (mxx + myy) / 2
    d = (mxx - myy) / 2
    disc2 = d * d + mxy * mxy
    safe = disc2 > 0
    disc = xp.sqrt(xp.where(safe, disc2, 1.0))
    disc = xp.where(safe, disc, 0.0)
    lam = half_tr + disc
    # Eigenvector (mxy, lam - mxx) or (lam - myy, mxy); pick the better conditioned one.
    v1x, v1y = mxy, lam - mxx
    v2x, v2y = lam - myy, mxy
    n1 = v1x * v1x + v1y * v1y
    n2 = v2x * v2x + v2y * v2y
    use1 = n1 >= n2
    vx = xp.where(use1, v1x, v2x)
    vy = xp.where(use1, v1y, v2y)
    nn = xp.where(use1, n1, n2)
    ok = nn > 0
    inv = 1 / xp.sqrt(xp.where(ok, nn, 1.0))
    vx = xp.where(ok, vx * inv, 1.0)
    vy = xp.where(ok, vy * inv, 0.0)
    return lam, vx, vy
