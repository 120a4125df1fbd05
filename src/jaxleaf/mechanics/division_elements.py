"""Wall-element values at a division as VirtualLeaf2021 sets them (host side, numpy).

Used by :func:`jaxleaf.mechanics.topology.divide_cell` in runs with the ``wall_elements``
effect (runs without it keep the length-shared split of :func:`~jaxleaf.mechanics.topology.
_split_element_values`, so their element values, which they never read, do not change).

What VirtualLeaf2021 does, re-implemented from its source:

* Storage. A ``WallElement`` (stiffness, base length; both NaN when new,
  src/Library/wallelement.h) is kept per *(node, cell)*: the element from that node to its
  successor in the cell's ring (src/Library/nodebase.cpp ``NodeBase::getWallElement``,
  src/Library/cellbase.cpp ``CellBase::fillWallElementInfo``). A ring change therefore moves a
  value to whatever element now starts at the node, and a division's daughter, a new cell
  (src/GUI/cell.cpp ``Cell::DivideWalls``: ``new Cell()``), finds none at the nodes it takes
  over: they stay keyed by the parent. jaxleaf keys elements by node pair, so this module models
  the (node, cell) store for the cells a division touches and writes the result back.
* Which elements exist. jaxleaf models the state in which every element of a ring has a
  ``WallElement`` before the division: true after reading a LeafML file
  (src/GUI/qtxmlwrite.cpp ``Cell::XMLRead``) and after each ``Plot``, whose ``Cell::Draw``
  (src/GUI/cell.cpp) calls ``getWallElement()`` on every element and so creates the missing
  ones, as in benchmarks/vl_stats.py's VirtualLeaf runs, which draw every step.
* The rule (src/GUI/cell.cpp ``Cell::splittWallElementsBetween``, called for the first then the
  second new node at the end of ``Cell::DivideWalls``; src/Library/wallelementinfo.cpp). At cut
  node ``n``, with ``b1 -> n -> a1`` in the parent ("this") and ``b2 -> n -> a2`` in the
  daughter, the parent's element at ``b1`` decides the branch: if it exists (the outer wall
  runs ``b1 -> n -> a2``), with ``r = |b1 n| / (|b1 n| + |a2 n|)`` and ``o`` the cell across::

      this  b1 -> n : updateFrom(old this element at b1, r)
      this  n -> a1 : updateBaseLength                      (a new-wall element)
      dau.  b2 -> n : updateBaseLength                      (a new-wall element)
      dau.  n -> a2 : updateFrom(old this element at b1, 1 - r)
      o     a2 -> n : updateFrom(old o element at a2, r)    (r, not 1 - r: as written)
      o     n -> b1 : updateFrom(old o element at a2, 1 - r)

  else the reverse branch (outer wall ``a1 -> n -> b2``, old elements at ``b2`` of this and at
  ``a1`` of ``o``) with the roles of the two updateBaseLength and updateFrom pairs swapped.
  ``updateFrom(old, f)`` sets the stiffness to ``old.stiffness()`` (the element's, or the
  cell's wall stiffness when NaN: ``CellBase::GetWallStiffness``, the cell's
  ``Tissue.cell["wall_stiffness"]``, default 1; for the dividing cell the parent's) and the
  base length to ``f`` times *the same stiffness* (``base_length = original->stiffness()``, a
  slip in ``WallElementInfo::updateFrom``: the length is not read); ``updateBaseLength`` sets
  the base length to ``length / elastic_limit`` and keeps the stiffness. Both create the
  ``WallElement`` where there is none.
  Consequences jaxleaf reproduces because they follow from the rule: at the second cut node the
  parent's element at ``b1`` is a new-wall node's, which does not exist, so the reverse branch
  runs with ``b1 = a2`` and ``r = 1/2``; with no interior new-wall nodes ``b1`` is the first cut
  node, whose element the first call created, so the forward branch runs on the new wall
  itself (its elements get stiffness 1, base 1/2) and ``o`` is the first cut's neighbour.
* Which cell is ``o``: ``Cell::findNeighbourCellOnDivide`` takes the first owner of ``b1`` (else
  of ``a1``) that is neither parent nor daughter, in the node's owner list, where
  ``Cell::ConstructConnections`` appends a cell anew each time it runs; during the division it
  runs for the neighbour across each new node (in cut order), then parent, daughter, and the
  outline when a cut was on it. jaxleaf orders the owners so (cells not re-connected first, by
  index, the outline last among them: the order before the division is not known) and takes
  the same first one; where that is the outline, nothing is set for ``o``, as VirtualLeaf
  (``if (!other->BoundaryPolP())``).
* Afterwards: the slip's base length lasts only until the next plastic update
  (src/GUI/mesh.cpp ``Mesh::WallRelaxation``, before the next sweep, as jaxleaf's
  :func:`jaxleaf.mechanics.energy.plastic_base_length`), which sets ``l / elastic_limit`` on
  every element with ``l > elastic_limit * b``; it stays where the element is shorter.
"""

from __future__ import annotations

import math

import numpy as np

_NAN = float("nan")
#: VirtualLeaf's default per-cell wall stiffness (src/Library/cellbase.cpp: ``wall_stiffness =
#: 1``), used for a tissue without ``Tissue.cell["wall_stiffness"]``.
CELL_WALL_STIFFNESS = 1.0


def _ring_nb(ring: list, v: int):
    """``(before, after)`` of node ``v`` in ``ring`` (VirtualLeaf ``Cell::findBeforeAfter``)."""
    i = ring.index(v)
    return ring[i - 1], ring[(i + 1) % len(ring)]


def cells_around(t, v: int, c: int) -> tuple[list, bool]:
    """Cells whose rings hold node ``v`` (starting from ``c``, which does), and whether ``v`` is
    on the outline; found by turning around ``v`` over the twin elements (no tissue scan)."""
    from .topology import edge_owners

    e = edge_owners(t)
    out, outline = [c], False
    for step in (0, 1):  # 0: across the element ending at v; 1: across the one starting at v
        cur = c
        while True:
            b, a = _ring_nb(t.cells[cur], v)
            nxt = e.get((v, b), -1) if step == 0 else e.get((a, v), -1)
            if nxt < 0:
                outline = True
                break
            if nxt == c or nxt in out:
                break
            out.append(nxt)
            cur = nxt
        if not outline:
            break  # went all the way round
    return out, outline


class _Store:
    """VirtualLeaf's (node, cell) -> [stiffness, base length] store for one division, read
    lazily from the tissue's pre-division values (``Tissue.elements``)."""

    def __init__(self, t, this: int, daughter: int, parent_ring: list, n_old: int):
        self.t, self.this, self.daughter = t, this, daughter
        self.parent_succ = {v: parent_ring[(i + 1) % len(parent_ring)]
                            for i, v in enumerate(parent_ring)}
        self.n_old = n_old
        self.vals: dict = {}
        self.touched: set = set()

    def _initial(self, v: int, c: int):
        if c == self.daughter or c < 0:
            return None  # a new cell (and the outline, which jaxleaf does not store)
        if c == self.this:
            w = self.parent_succ.get(v)
        else:
            ring = self.t.cells[c]
            if v >= self.n_old or v not in ring:
                return None
            i = ring.index(v)
            w = next(x for x in ring[i + 1:] + ring[:i] if x < self.n_old)  # old successor
        if w is None:
            return None
        return list(self.t.elements.get((v, w), (_NAN, _NAN)))

    def get(self, v: int, c: int):
        if (v, c) not in self.vals:
            self.vals[(v, c)] = self._initial(v, c)
        return self.vals[(v, c)]

    def create(self, v: int, c: int) -> list:
        """``WallElementInfo::getWallElement``: the element, inserted (NaN, NaN) if missing."""
        x = self.get(v, c)
        if x is None:
            x = self.vals[(v, c)] = [_NAN, _NAN]
        self.touched.add(c)
        return x


def _stiffness(copy: list, cell_w: float) -> float:
    """``WallElementInfo::stiffness`` of a backed-up element: its own, else its cell's wall
    stiffness ``cell_w`` (``getCell()->GetWallStiffness()``, src/Library/wallelementinfo.cpp)."""
    return copy[0] if not math.isnan(copy[0]) else cell_w


def apply_division_rule(t, this: int, daughter: int, parent_ring: list, cut_nodes: list,
                        splits: list, n_old: int, elastic_limit: float) -> None:
    """Set ``t.elements`` of the cells touched by a committed division as VirtualLeaf2021.

    ``this``/``daughter``: jaxleaf indices of the cells playing VirtualLeaf's parent and daughter
    (the daughter holds the ring part after VirtualLeaf's first cut); ``parent_ring``: the
    dividing cell's ring before the division; ``cut_nodes``: the two cut nodes in VirtualLeaf's
    order; ``splits``: per cut, ``(a, b, across)`` when a new node split the parent's element
    ``a -> b`` (``across``: the cell across it, -1 the outline), None when the cut reused a node;
    ``n_old``: the node count before the division; ``elastic_limit``: VirtualLeaf's
    ``elastic_limit`` (1.15). Rings (``t.cells``) and positions are final. See the module
    docstring for the rule.
    """
    st = _Store(t, this, daughter, parent_ring, n_old)
    pos = t.pos
    lim = float(elastic_limit)
    # Owner lists (Cell::ConstructConnections appends anew): the neighbours across new nodes,
    # parent, daughter, then the outline if a new node went on it; every other owner before.
    reconnected = [sp[2] for sp in splits if sp is not None and sp[2] >= 0] + [this, daughter]
    if any(sp is not None and sp[2] < 0 for sp in splits):
        reconnected.append(-1)

    def first_other(v: int):
        """``Cell::findOtherCell``: the first owner of ``v`` not parent or daughter."""
        cells, outline = cells_around(t, v, this)
        members = set(cells) | ({-1} if outline else set())
        owners = sorted(x for x in cells if x not in reconnected)
        if outline and -1 not in reconnected:
            owners.append(-1)
        owners += [x for x in reconnected if x in members]
        return next((x for x in owners if x not in (this, daughter)), None)

    def length(a, b):
        return float(np.hypot(*(pos[b] - pos[a])))

    ws = t.cell.get("wall_stiffness")
    parent = min(this, daughter)  # the dividing cell's index (the other is appended later)

    def cell_w(c) -> float:
        """The wall stiffness of cell ``c`` (both daughters carry the parent's, which is
        ``CellBase::wall_stiffness`` of VirtualLeaf's parent, whose elements are copied)."""
        if ws is None:
            return CELL_WALL_STIFFNESS
        return float(ws[parent] if c in (this, daughter) else ws[c])

    def update_from(c, frm, copy, f, owner):
        s = _stiffness(copy, cell_w(owner))
        x = st.create(frm, c)
        x[0], x[1] = s, s * f  # base_length = original->stiffness() (VirtualLeaf's slip)

    def update_base(c, frm, to):
        st.create(frm, c)[1] = length(frm, to) / lim

    for n in cut_nodes:
        b1, a1 = _ring_nb(t.cells[this], n)
        b2, a2 = _ring_nb(t.cells[daughter], n)
        o = first_other(b1)
        if o is None:
            o = first_other(a1)
        reverse = st.get(b1, this) is None
        if not reverse:
            old_this, old_o = (b1, this), (a2, o)
        else:
            old_this, old_o = (b2, this), (a1, o)
        copy_this = list(st.create(*old_this))
        copy_o = list(st.create(*old_o)) if o is not None else None
        lb, la = length(b1, n), length(a2, n)
        r = lb / (lb + la) if lb + la > 0 else 0.5
        if not reverse:
            update_from(this, b1, copy_this, r, this)
            update_base(this, n, a1)
            update_base(daughter, b2, n)
            update_from(daughter, n, copy_this, 1.0 - r, this)
            if o is not None and o >= 0:
                update_from(o, a2, copy_o, r, o)
                update_from(o, n, copy_o, 1.0 - r, o)
        else:
            update_base(this, b1, n)
            update_from(this, n, copy_this, r, this)
            update_from(daughter, b2, copy_this, 1.0 - r, this)
            update_base(daughter, n, a2)
            if o is not None and o >= 0:
                update_from(o, a1, copy_o, r, o)
                update_from(o, n, copy_o, 1.0 - r, o)

    # Write back every ring the division or the rule touched (values read before any write,
    # since the store reads the old ones lazily); the split elements' old keys go.
    cells = {this, daughter} | {sp[2] for sp in splits if sp is not None and sp[2] >= 0} | {
        c for c in st.touched if c >= 0}
    new = {}
    for c in sorted(cells):
        ring = t.cells[c]
        for a, b in zip(ring, ring[1:] + ring[:1]):
            new[(a, b)] = st.get(a, c)
    for sp in splits:
        if sp is not None:
            t.elements.pop((sp[0], sp[1]), None)
            t.elements.pop((sp[1], sp[0]), None)
    for k, x in new.items():
        if x is None or (math.isnan(x[0]) and math.isnan(x[1])):
            t.elements.pop(k, None)
        else:
            t.elements[k] = (float(x[0]), float(x[1]))
