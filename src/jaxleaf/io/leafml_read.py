"""Reading VirtualLeaf's LeafML files into a :class:`Tissue` (see :mod:`jaxleaf.io.leafml` for
the format and conventions; the public names are importable from there)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..tissue.tissue import WALL_NORMAL, WALL_TYPE_NAMES, Tissue, TissueError, junction_nodes
from ._leafml_common import (
    _CELL_DERIVED,
    _CELL_FLAG,
    _CELL_FLOAT,
    _CELL_INT,
    BOUNDARY_TYPES,
    _cyclic_equal,
    _cyclic_subsequence,
    _parse_root,
    _read_params,
    _Reader,
)


def read_leafml(path, with_params: bool = False, chem_names=None, wall_chem_names=None):
    """Read a VirtualLeaf LeafML file (plain or gzip-compressed) into a validated :class:`Tissue`.

    Args:
        path: the ``.xml`` (or gzip-compressed) file.
        with_params: also return the ``<parameter>`` block as a dict (``name -> value``: bool,
            int for VirtualLeaf's integer parameters, float, str, or a list of floats for
            ``<valarray>``), plus ``edge_rest_length`` from ``<nodes target_length>``.
        chem_names, wall_chem_names: names for the cell chemicals / transporters (default
            ``c0, c1, ...`` / ``tr0, tr1, ...``); lengths must match the file.

    Returns ``tissue`` or ``(tissue, params)``. ``tissue.time`` is the file's ``simtime``.
    Raises :class:`LeafMLError` naming the file and element for malformed or inconsistent files.
    """
    path = Path(path)
    r = _Reader(path)
    root = _parse_root(path, r)
    warned = set()

    def warn_once(kind, msg):
        if kind not in warned:
            warned.add(kind)
            warnings.warn(f"{r.name}: {msg}", stacklevel=3)

    # --- nodes
    nodes_el = root.find("nodes")
    if nodes_el is None:
        raise r.err("no <nodes> element")
    node_els = nodes_el.findall("node")
    if not node_els:
        raise r.err("<nodes> holds no <node>")
    N = len(node_els)
    pos = np.array([[r.float(n, "x", f"node {i}"), r.float(n, "y", f"node {i}")]
                    for i, n in enumerate(node_els)], np.float64)
    fixed = np.array([r.bool(n, "fixed", f"node {i}") for i, n in enumerate(node_els)], bool)
    sam = np.array([r.bool(n, "sam", f"node {i}") for i, n in enumerate(node_els)], bool)

    # --- cells (ordered by their index attribute, which walls refer to)
    cells_el = root.find("cells")
    if cells_el is None:
        raise r.err("no <cells> element")
    cell_els = cells_el.findall("cell")
    if not cell_els:
        raise r.err("<cells> holds no <cell>")
    C = len(cell_els)
    idx = [r.int(c, "index", f"cell number {i}", default=i) for i, c in enumerate(cell_els)]
    if sorted(idx) != list(range(C)):
        dup = sorted({i for i in idx if idx.count(i) > 1} | {i for i in idx if not 0 <= i < C})
        raise r.err(f"cell indices must be 0..{C - 1} once each (bad: {dup[:5]})")
    by_index = [None] * C
    for i, c in zip(idx, cell_els):
        by_index[i] = c
    cell_els = by_index
    rings = [[r.ref(n, "n", f"cell {ci}", N, "node") for n in c.findall("node")]
             for ci, c in enumerate(cell_els)]
    # Per-element values (VirtualLeaf2021): <node n stiffness base_length> of a cell is the
    # element from that node to the next one of the ring (src/GUI/qtxmlwrite.cpp
    # Cell::XMLAddCore); "nan" is VirtualLeaf's "unset".
    elements = {}
    for ci, c in enumerate(cell_els):
        ring = rings[ci]
        for i, n in enumerate(c.findall("node")):
            if n.get("stiffness") is None and n.get("base_length") is None:
                continue
            vals = []
            for a in ("stiffness", "base_length"):
                x = n.get(a)
                try:
                    vals.append(float(x) if x is not None else np.nan)
                except ValueError:
                    raise r.err(f"cell {ci} node {i}: {a}={x!r} is not a number") from None
            if np.isnan(vals).all():
                continue  # both unset: the default of a missing element (Tissue.elements)
            elements[(ring[i], ring[(i + 1) % len(ring)])] = tuple(vals)
    bp_el = cells_el.find("boundary_polygon")
    bp = None
    if bp_el is not None:
        bp = [r.ref(n, "n", "boundary_polygon", N, "node") for n in bp_el.findall("node")]

    # Orientation: jaxleaf needs CCW rings (positive area, y up).
    def area(ring):
        p = pos[ring]
        return 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])

    areas = np.array([area(g) if len(g) >= 3 else 0.0 for g in rings])
    if np.all(areas < 0):
        warn_once("cw", "cell rings are stored clockwise; reversed to counter-clockwise")
        rings = [g[::-1] for g in rings]
        bp = bp[::-1] if bp is not None else None
        elements = {(b, a): v for (a, b), v in elements.items()}
    elif np.any(areas < 0) and np.any(areas > 0):
        bad = int(np.nonzero(areas < 0)[0][0]) if np.sum(areas < 0) <= np.sum(areas > 0) else int(
            np.nonzero(areas > 0)[0][0])
        raise r.err(f"cell {bad} is oriented against the other cells (mixed clockwise and "
                    "counter-clockwise rings)")

    # --- cell attributes
    def cell_attr_columns():
        cols = {}
        for jn in _CELL_FLOAT.values():
            cols[jn] = np.zeros(C)
        for k in _CELL_FLAG + _CELL_INT + ("boundary_type",):
            cols[k] = np.zeros(C, np.int32)
        extra_names = []
        for c in cell_els:
            for a in c.attrib:
                if a not in _CELL_FLOAT and a not in _CELL_FLAG + _CELL_INT + _CELL_DERIVED \
                        and a not in extra_names:
                    extra_names.append(a)
        for ci, c in enumerate(cell_els):
            w = f"cell {ci}"
            for a, jn in _CELL_FLOAT.items():
                d = {"target_area": abs(areas[ci]), "target_length": 60.0}.get(a, 0.0)
                cols[jn][ci] = r.float(c, a, w, default=d)
            for a in _CELL_FLAG:
                cols[a][ci] = r.bool(c, a, w)
            for a in _CELL_INT:
                cols[a][ci] = r.int(c, a, w, default=0)
            b = c.get("boundary", "None")
            if b in BOUNDARY_TYPES:
                cols["boundary_type"][ci] = BOUNDARY_TYPES.index(b)
            elif b.isdigit() and int(b) < len(BOUNDARY_TYPES):
                cols["boundary_type"][ci] = int(b)
            elif b == "false":
                # VirtualLeaf's schema (data/leaves/vleaf.xsd, CellType) types a cell's boundary
                # as xs:boolean, and its example vleaf.xml writes "false": no boundary type.
                cols["boundary_type"][ci] = 0
            else:
                raise r.err(f"{w}: boundary={b!r} is not one of {', '.join(BOUNDARY_TYPES)} "
                            "(or their index 0..3, or false)")
        for a in extra_names:  # model-specific attributes: keep numbers and booleans
            raw = [c.get(a) for c in cell_els]
            low = [s.strip().lower() for s in raw if s is not None]
            if all(s in ("true", "false") for s in low):
                cols[a] = np.array([(s or "").strip().lower() == "true" for s in raw], np.int32)
                continue
            try:
                vals = [float(s) if s is not None else 0.0 for s in raw]
            except ValueError:
                warn_once(f"attr{a}", f"cell attribute {a!r} is not numeric; not kept")
                continue
            isint = all(s is None or s.strip().lstrip("-").isdigit() for s in raw)
            cols[a] = np.array(vals, np.int32 if isint else np.float64)
        return cols

    cell = cell_attr_columns()
    chem_lists = [r.vals(c.find("chem"), f"cell {ci} chem") for ci, c in enumerate(cell_els)]
    n_chem = max([r.int(cells_el, "nchem", "<cells>", default=0)] + [len(v) for v in chem_lists])
    chem = np.zeros((C, n_chem))
    for ci, v in enumerate(chem_lists):
        chem[ci, : len(v)] = v

    # --- walls of the file
    walls_el = root.find("walls")
    vl_walls, empty = {}, []
    for i, w in enumerate(walls_el.findall("wall") if walls_el is not None else []):
        wi = r.int(w, "index", f"wall number {i}", default=i)
        what = f"wall {wi}"
        if wi in vl_walls or wi in empty:
            raise r.err(f"wall index {wi} appears twice")
        c1 = r.ref(w, "c1", what, C, "cell", lo=-1)
        c2 = r.ref(w, "c2", what, C, "cell", lo=-1)
        n1 = r.ref(w, "n1", what, N, "node")
        n2 = r.ref(w, "n2", what, N, "node")
        if c1 == c2:
            raise r.err(f"{what} has the same cell {c1} on both sides")
        wt = w.get("wall_type", "normal")
        if wt not in WALL_TYPE_NAMES:
            raise r.err(f"{what}: wall_type={wt!r} is not one of {', '.join(WALL_TYPE_NAMES)}")
        tr = (r.vals(w.find("transporters1"), f"{what} transporters1"),
              r.vals(w.find("transporters2"), f"{what} transporters2"))
        if n1 == n2:
            # A wall from a node to itself holds no element. VirtualLeaf2021's wall sliding
            # leaves one when it shortens a one-element wall (src/Library/cellwallcurve.cpp
            # CellWallCurve::removeSpike: wallc2c3->replaceNode(c, b) on a wall from c to b),
            # and writes it with length 0. It describes no wall of the cells: left out with
            # a warning, unless it carries transporters (they would be lost).
            if any(np.any(np.asarray(v) != 0) for v in tr):
                raise r.err(f"{what} runs from node {n1} to itself (no wall element) but carries "
                            "non-zero transporters, which would be lost")
            empty.append(wi)
            continue
        vl_walls[wi] = (c1, c2, n1, n2, WALL_TYPE_NAMES.index(wt), tr)
    if empty:
        warn_once("empty", f"{len(empty)} wall(s) run from a node to itself (no wall element, "
                  f"left by VirtualLeaf2021's wall sliding), left out: wall {empty[0]}"
                  + (f" and {len(empty) - 1} more" if len(empty) > 1 else ""))
    n_wall_chem = max([len(t) for v in vl_walls.values() for t in v[5]], default=0)

    # Cell -> wall refs (by the wall's index attribute): redundant, so only checked.
    for ci, c in enumerate(cell_els + ([bp_el] if bp_el is not None else [])):
        own = ci if ci < C else -1
        who = f"cell {ci}" if ci < C else "boundary_polygon"
        for x in c.findall("wall"):
            wi = r.int(x, "w", who)
            if wi in empty:
                continue
            if wi not in vl_walls:
                raise r.err(f"{who} refers to wall {wi}, which does not exist")
            if own not in vl_walls[wi][:2]:
                warn_once("wallref", f"{who} lists wall {wi}, which does not border it "
                          f"(between {vl_walls[wi][0]} and {vl_walls[wi][1]}); refs ignored")

    # --- the tissue
    names = tuple(chem_names) if chem_names is not None else tuple(f"c{i}" for i in range(n_chem))
    wnames = (tuple(wall_chem_names) if wall_chem_names is not None
              else tuple(f"tr{i}" for i in range(n_wall_chem)))
    if len(names) != n_chem or len(wnames) != n_wall_chem:
        raise r.err(f"file has {n_chem} chemicals and {n_wall_chem} transporters, got names "
                    f"{names} and {wnames}")
    base_area = r.float(cells_el, "base_area", "<cells>", default=0.0)
    t = Tissue(pos=pos, cells=rings, node_fixed=fixed, node_sam=sam, cell=cell, chem=chem,
               chem_names=names, wall_chem_names=wnames, base_area=base_area,
               time=r.float(root, "simtime", "<leaf>", default=0.0), elements=elements)
    try:
        t.validate()
    except TissueError as e:
        raise r.err(str(e)) from None
    outline = t.topology.outline.tolist()
    if bp is not None and not _cyclic_equal(outline, bp):
        # grid.xml's boundary_polygon lists only the 4 corners of its 200-node outline: the
        # polygon is redundant with the rings (jaxleaf derives the outline), so a polygon that
        # runs along the outline through some of its nodes, in order, is only reported.
        if len(set(bp)) != len(bp) or len(bp) < 3 or not _cyclic_subsequence(outline, bp):
            raise r.err("boundary_polygon does not run along the outline of the cells")
        warn_once("bp", f"boundary_polygon lists {len(bp)} of the {len(outline)} outline nodes "
                  "(in order); jaxleaf uses the outline of the cells")

    # Wall identities: VirtualLeaf's walls end where the file says (n1, n2), which may be a node
    # where the neighbour does not change (two walls of one pair meeting there). Such ends become
    # wall breaks, so jaxleaf derives the file's walls; ends at junctions need no flag.
    # Only an end inside a wall of the file wall's own pair counts: a file wall between cells
    # that do not touch must not cut other walls (it is reported below, as having no match).
    topo0 = t.topology
    s0 = np.nonzero(topo0.he_side == 0)[0]
    inner = s0[topo0.he_wall[topo0.he_nexti[s0]] == topo0.he_wall[s0]]
    wc = topo0.wall_cells[topo0.he_wall[inner]]
    inside = set(zip(wc[:, 0].tolist(), wc[:, 1].tolist(), topo0.he_next[inner].tolist()))
    brk = np.zeros(N, bool)
    for c1, c2, n1, n2, _, _ in vl_walls.values():
        pair = (min(c1, c2), max(c1, c2)) if min(c1, c2) >= 0 else (max(c1, c2), -1)
        for n in (n1, n2):
            if (*pair, n) in inside:
                brk[n] = True
    brk &= ~junction_nodes(topo0, N)
    if brk.any():
        t.wall_break = brk
        t.touch()
    topo = t.topology
    _match_walls(t, topo, vl_walls, n_wall_chem, r)
    if n_wall_chem:  # a wall the file does not list has no transporters (as jaxleaf writes it)
        for k in topo.wall_keys:
            t.wall_state.setdefault(k, np.zeros((2, n_wall_chem)))
    if with_params:
        params = _read_params(root, r)
        params["edge_rest_length"] = r.float(nodes_el, "target_length", "<nodes>", default=3.09017)
        return t, params
    return t


def read_leafml_parameters(path) -> dict:
    """Only the ``<parameter>`` block of a LeafML file (plain or gzip-compressed), as
    :func:`read_leafml` with ``with_params`` gives it, without building the tissue (plus
    ``edge_rest_length`` from ``<nodes target_length>`` when the file has ``<nodes>``).
    Raises :class:`LeafMLError` for an unreadable or malformed file."""
    path = Path(path)
    r = _Reader(path)
    root = _parse_root(path, r)
    params = _read_params(root, r)
    nodes_el = root.find("nodes")
    if nodes_el is not None:
        params["edge_rest_length"] = r.float(nodes_el, "target_length", "<nodes>", default=3.09017)
    return params


def _match_walls(t: Tissue, topo, vl_walls: dict, n_wall_chem: int, r: _Reader) -> None:
    """Give each file wall's transporters and type to the jaxleaf wall it describes: the wall of
    the same cell pair with the same end nodes (as a set; in order only where two walls of a pair
    share both ends, a lone cell's margin cut at two breaks). Raises one LeafMLError line for a
    file wall with no counterpart, or two file walls describing one wall."""
    by_pair = {}
    for w, k in enumerate(topo.wall_keys):
        by_pair.setdefault((k[0], k[1]), []).append(w)
    taken = {}
    for wi, (c1, c2, n1, n2, wt, tr) in sorted(vl_walls.items()):
        pair = (min(c1, c2), max(c1, c2)) if min(c1, c2) >= 0 else (max(c1, c2), -1)
        cand = by_pair.get(pair, [])
        if len(cand) > 1:
            cand = [w for w in cand if set(topo.wall_nodes[w].tolist()) == {n1, n2}]
        if len(cand) > 1:  # same ends: their order in the key's first cell's ring decides
            ordered = (n1, n2) if c1 == pair[0] else (n2, n1)
            cand = [w for w in cand if tuple(topo.wall_nodes[w].tolist()) == ordered]
        if len(cand) != 1:
            side = "the outside" if pair[1] < 0 else f"cell {pair[1]}"
            raise r.err(f"wall {wi} (between cell {pair[0]} and {side}, nodes {n1}-{n2}) has no "
                        "counterpart in the tissue's cells")
        w = cand[0]
        if w in taken:
            raise r.err(f"walls {taken[w]} and {wi} both describe the wall between cells {pair} "
                        f"(nodes {n1}-{n2})")
        taken[w] = wi
        key = topo.wall_keys[w]
        s = np.zeros((2, n_wall_chem))
        s[0, : len(tr[0])], s[1, : len(tr[1])] = tr
        t.wall_state[key] = s if c1 == key[0] else s[::-1].copy()
        if wt != WALL_NORMAL:
            t.wall_type[key] = wt
