"""VirtualLeaf's LeafML files (XML, optionally gzip-compressed): read into a Tissue, write back.

What is read (see ../shared/MODEL.md, "VirtualLeaf's file format"):
- ``<nodes target_length>`` of ``<node x y fixed boundary sam>`` in index order. ``boundary`` is
  ignored (jaxleaf derives the outline from the rings); ``target_length`` is the edge rest length
  L_T, returned among the parameters as ``edge_rest_length``.
- ``<cells base_area nchem>`` of ``<cell index ...>`` with ordered ``<node n>`` refs, ``<wall w>``
  refs and ``<chem><val v/>...``; then ``<boundary_polygon index="-1">``, the outline (checked
  against the outline jaxleaf derives). Stored areas are ignored: geometry is recomputed.
- ``<walls>`` of ``<wall index c1 c2 n1 n2 length wall_type>`` with ``<transporters1/2>``.
- ``<parameter>`` of ``<par name val>`` / ``<par name><valarray><val v/>...``: see
  :func:`read_leafml` (``with_params``) and :func:`map_parameters`.

Conventions and fixes:
- Orientation: every real VirtualLeaf file checked (the 8 in ``virtualleaf-leaves/``) stores
  counter-clockwise rings (y up, positive signed area), as jaxleaf needs. A file whose rings are
  all clockwise (e.g. drawn in y-down image coordinates) has every ring and the boundary polygon
  reversed on reading (positions untouched), with a warning; mixed orientations are an error.
- Walls are not taken from the file: jaxleaf derives them from the rings (``topology.wall_keys``).
  Each VirtualLeaf wall is matched to the jaxleaf wall with the same cell pair (by its junction
  nodes when a pair has several walls); its transporters go to ``tissue.wall_state[key]`` with
  side 0 = the key's first cell (VirtualLeaf's ``transporters1`` belong to its ``c1``, so sides
  swap when its ``c1`` is the key's second cell) and its type to ``tissue.wall_type``.
  A file's ``n1``/``n2`` order is not relied on (files written by other tools use any order).
- Cell->wall refs are resolved by the wall's ``index`` attribute, never by position (VirtualLeaf
  reads them as positions; the writer here always writes ``index`` == position, so VirtualLeaf
  reads our files correctly either way). They are redundant with the rings: a ref to a missing wall
  is an error, a ref to a wall not bordering the cell only a warning.
- VirtualLeaf sizes transporter vectors by its model's ``nchem``; jaxleaf's ``n_wall_chem`` is the
  longest ``transporters`` list in the file (0 when they are all empty), names ``tr0, tr1, ...``
  unless given. Cell chemicals are ``c0, c1, ...`` unless given.
- Counts (``n`` attributes) are not trusted (lateralRoot.xml says ``walls n="568"`` and has 449).

Per-cell attributes kept in ``tissue.cell``: ``target_area``, ``target_length``,
``lambda_length`` (from ``lambda_celllength``), ``cell_type`` (int32), ``stiffness`` (float64),
``fixed``, ``pin_fixed``, ``dead``, ``source`` (int32 0/1), ``div_counter`` (int32),
``boundary_type`` (int32 index into :data:`BOUNDARY_TYPES`, VirtualLeaf's cell ``boundary``); any
other numeric or boolean attribute under its own name. ``area`` and ``at_boundary`` are derived.

Wall elements (VirtualLeaf2021): a cell's ``<node n stiffness base_length>`` holds the values of
the element from that node to the next node of the ring; they go to ``tissue.elements`` and are
written back the same way (``nan`` = unset). VirtualLeaf2021 itself does not read them back: its
``Cell::XMLRead`` (src/GUI/qtxmlwrite.cpp) applies a value only when it is NaN
(``if (std::isnan(tmp_stiffness[i]))``), so a loaded element is always unset there; jaxleaf reads
the values. :func:`mechanics_terms` maps ``compatibility_level`` to jaxleaf's energy effects.
"""

from __future__ import annotations

import gzip
import time as _time
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..tissue.tissue import WALL_NORMAL, WALL_TYPE_NAMES, Tissue, TissueError

#: VirtualLeaf's cell boundary types (the cell attribute ``boundary``).
BOUNDARY_TYPES = ("None", "NoFlux", "SourceSink", "SAM")

#: Every parameter name of VirtualLeaf 1.0 and VirtualLeaf2021 (the union over the shipped files),
#: plus ``edge_rest_length`` (the ``<nodes target_length>`` attribute). jaxleaf uses these names.
KNOWN_PARAMETERS = frozenset(
    """D Pi_tot T alignment_lambda arrowcolor arrowsize aux1decay aux1decaymeso aux1prod
    aux1prodmeso aux1transport aux_breakdown aux_cons auxin_dependent_growth b1 b2 b3 b4 bend_lambda
    betaD betaN betaR c c0 cell_div_expansion_rate cell_expansion_rate cell_outline_color
    cellnumsize collapse_node_threshold compatibility_level constituous_expansion_limit copy_wall d
    datadir dir1 dir2 dt e elastic_modulus energy_threshold eps export_fn_prefix export_interval f
    gamma gammaD gammaN gammaR i1 i2 i3 i4 i5 initval k k1 k2 k2van3 ka kap kaux1 kc km kr krs kt
    lambda_celllength lambda_length leaf_tip_source maxt mc_cell_stepsize mc_stepsize
    morphogen_div_threshold morphogen_expansion_threshold movie mu nit node_mag nodenumsize nu
    ode_accuracy outlinewidth pin_breakdown pin_breakdown_internal pin_prod pin_prod_in_epidermis
    potential_slide_angle r rd_dt rel_cell_div_threshold rel_perimeter_stiffness resize_stride rho0
    rho1 rseed s1 s2 s3 sam_auxin sam_auxin_breakdown sam_efflux source storage_stride
    target_length tau textcolor transport van3autokat van3prod van3sat vessel_expansion_rate
    vessel_inh_level xml_storage_stride yielding_threshold edge_rest_length""".split()
)
# Integer-typed VirtualLeaf parameters (VirtualLeaf parses these with toInt: never write "1.0").
_INT_PARAMETERS = frozenset(
    "arrowsize cellnumsize nodenumsize outlinewidth resize_stride export_interval storage_stride "
    "xml_storage_stride nit rseed constituous_expansion_limit i1 i2 i3 i4 i5 "
    "compatibility_level".split()
)

_BOOL = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False}
_CELL_FLOAT = {"target_area": "target_area", "target_length": "target_length",
               "lambda_celllength": "lambda_length", "stiffness": "stiffness"}
_CELL_FLAG = ("fixed", "pin_fixed", "dead", "source")
_CELL_INT = ("div_counter", "cell_type")
_CELL_DERIVED = ("index", "area", "at_boundary", "boundary")  # boundary handled apart
# VirtualLeaf's attribute order on <cell> (its writer's order), for files that look native.
_CELL_ATTR_ORDER = ("index", "area", "target_area", "target_length", "lambda_celllength",
                    "stiffness", "fixed", "pin_fixed", "at_boundary", "dead", "source", "boundary",
                    "div_counter", "cell_type")


class LeafMLError(ValueError):
    """A LeafML file cannot be read; the message names the file and the offending element."""


def _fmt(x) -> str:
    """Shortest text that reads back to the same float; integral values without '.0'."""
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


class _Reader:
    """Parsing helpers that turn every bad value into one LeafMLError line naming the element."""

    def __init__(self, path):
        self.name = str(path)

    def err(self, msg) -> LeafMLError:
        return LeafMLError(f"{self.name}: {msg}")

    def _parse(self, el, attr, what, default, parse, kind):
        s = el.get(attr)
        if s is None:
            if default is None:
                raise self.err(f"{what} has no {attr!r} attribute")
            return default
        try:
            return parse(s)
        except ValueError:
            raise self.err(f"{what}: {attr}={s!r} is not {kind}") from None

    def float(self, el, attr, what, default=None):
        v = self._parse(el, attr, what, default, float, "a number")
        if not np.isfinite(v):
            raise self.err(f"{what}: {attr}={el.get(attr)!r} is not finite")
        return v

    def int(self, el, attr, what, default=None):
        return self._parse(el, attr, what, default, int, "an integer")

    def bool(self, el, attr, what, default=False):
        s = el.get(attr)
        if s is None:
            return default
        if s.strip().lower() not in _BOOL:
            raise self.err(f"{what}: {attr}={s!r} is not a boolean (true/false)")
        return _BOOL[s.strip().lower()]

    def vals(self, el, what) -> list:
        if el is None:
            return []
        return [self.float(v, "v", f"{what} value {i}") for i, v in enumerate(el.findall("val"))]

    def ref(self, el, attr, what, n, kind, lo=0):
        i = self.int(el, attr, what)
        if not lo <= i < n:
            raise self.err(f"{what} refers to {kind} {i}, which does not exist ({lo}..{n - 1})")
        return i


def _parse_root(path: Path, r: _Reader) -> ET.Element:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise r.err(f"cannot read ({e.strerror or e})") from None
    if data[:2] == b"\x1f\x8b":  # gzip magic: VirtualLeaf (libxml2) reads these transparently
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as e:
            raise r.err(f"corrupt gzip data ({e})") from None
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise r.err(f"malformed XML ({e})") from None
    if root.tag != "leaf":
        raise r.err(f"root element is <{root.tag}>, not <leaf> (not a LeafML file)")
    return root


def _par_value(name: str, s: str):
    if s.strip().lower() in ("true", "false"):
        return s.strip().lower() == "true"
    try:
        return int(s) if name in _INT_PARAMETERS else float(s)
    except ValueError:
        try:
            return float(s)
        except ValueError:
            return s


def _read_params(root, r: _Reader) -> dict:
    params = {}
    for blk in root.findall("parameter"):
        for i, p in enumerate(blk.findall("par")):
            name = p.get("name")
            if name is None:
                raise r.err(f"<par> number {i} has no 'name' attribute")
            if p.get("val") is not None:
                params[name] = _par_value(name, p.get("val"))
            else:
                va = p.find("valarray")
                params[name] = r.vals(va, f"parameter {name!r}")
    return params


def map_parameters(params: dict, source=None, warn: bool = True):
    """Split a parameter dict into names jaxleaf knows and the rest.

    Returns ``(known, unknown)``: ``known`` maps jaxleaf names (VirtualLeaf's names, e.g. ``T``,
    ``lambda_length``, ``mc_stepsize``, ``D`` (a list, one per chemical), ``rd_dt``,
    ``edge_rest_length``) to values; ``unknown`` is the sorted list of other names. With ``warn``,
    unknown names are reported in one warning (naming ``source``, e.g. the file), never fatal.
    """
    known = {k: v for k, v in params.items() if k in KNOWN_PARAMETERS}
    unknown = sorted(k for k in params if k not in KNOWN_PARAMETERS)
    if unknown and warn:
        where = f"{source}: " if source is not None else ""
        warnings.warn(f"{where}unknown VirtualLeaf parameters ignored: {', '.join(unknown)}",
                      stacklevel=2)
    return known, unknown


#: VirtualLeaf2021's ``compatibility_level`` bit that switches on its wall-element mechanics
#: (src/GUI/mesh.h ``WALL_STIFFNESS_HAMILTONIAN``); its default is 0xFFFF
#: (src/Library/parameter.cpp), so a file without the parameter asks for it.
WALL_STIFFNESS_HAMILTONIAN = 1


def mechanics_terms(params: dict) -> tuple:
    """The energy effects a VirtualLeaf file's parameters ask for: ``("area",
    "wall_elements")`` when its ``compatibility_level`` (default 0xFFFF) has the
    ``WALL_STIFFNESS_HAMILTONIAN`` bit, else the classic ``("area", "wall_springs")``
    (``compatibility_level`` 0). A tissue without element values has the same energy either way
    (:class:`jaxleaf.mechanics.energy.WallElements`). VirtualLeaf's other bit (2, wall sliding) is
    not in jaxleaf. Add ``"cell_length"`` yourself where the file's ``lambda_celllength`` is set."""
    level = int(params.get("compatibility_level", 0xFFFF))
    spring = "wall_elements" if level & WALL_STIFFNESS_HAMILTONIAN else "wall_springs"
    return ("area", spring)


def _cyclic_equal(a: list, b: list) -> bool:
    if len(a) != len(b) or not a:
        return len(a) == len(b)
    try:
        i = a.index(b[0])
    except ValueError:
        return False
    return a[i:] + a[:i] == b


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
            else:
                raise r.err(f"{w}: boundary={b!r} is not one of {', '.join(BOUNDARY_TYPES)}")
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
    vl_walls = {}
    for i, w in enumerate(walls_el.findall("wall") if walls_el is not None else []):
        wi = r.int(w, "index", f"wall number {i}", default=i)
        what = f"wall {wi}"
        if wi in vl_walls:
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
        vl_walls[wi] = (c1, c2, n1, n2, WALL_TYPE_NAMES.index(wt), tr)
    n_wall_chem = max([len(t) for v in vl_walls.values() for t in v[5]], default=0)

    # Cell -> wall refs (by the wall's index attribute): redundant, so only checked.
    for ci, c in enumerate(cell_els + ([bp_el] if bp_el is not None else [])):
        own = ci if ci < C else -1
        who = f"cell {ci}" if ci < C else "boundary_polygon"
        for x in c.findall("wall"):
            wi = r.int(x, "w", who)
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
    topo = t.topology
    if bp is not None and not _cyclic_equal(topo.outline.tolist(), bp):
        raise r.err("boundary_polygon does not run along the outline of the cells")

    # Match file walls to jaxleaf walls: same cell pair, junction nodes to disambiguate.
    by_pair = {}
    for w, k in enumerate(topo.wall_keys):
        by_pair.setdefault((k[0], k[1]), []).append(w)
    taken = {}
    for wi, (c1, c2, n1, n2, wt, tr) in sorted(vl_walls.items()):
        pair = (min(c1, c2), max(c1, c2)) if min(c1, c2) >= 0 else (max(c1, c2), -1)
        cand = by_pair.get(pair, [])
        if len(cand) > 1:
            cand = [w for w in cand if set(topo.wall_nodes[w].tolist()) == {n1, n2}] or cand[:0]
        if len(cand) != 1:
            side = "the outside" if pair[1] < 0 else f"cell {pair[1]}"
            raise r.err(f"wall {wi} (between cell {pair[0]} and {side}, nodes {n1}-{n2}) has no "
                        "counterpart in the tissue's cells")
        w = cand[0]
        if w in taken:
            raise r.err(f"walls {taken[w]} and {wi} both describe the wall between cells {pair}")
        taken[w] = wi
        key = topo.wall_keys[w]
        s = np.zeros((2, n_wall_chem))
        s[0, : len(tr[0])], s[1, : len(tr[1])] = tr
        t.wall_state[key] = s if c1 == key[0] else s[::-1].copy()
        if wt != WALL_NORMAL:
            t.wall_type[key] = wt
    if with_params:
        params = _read_params(root, r)
        params["edge_rest_length"] = r.float(nodes_el, "target_length", "<nodes>", default=3.09017)
        return t, params
    return t


def name_chemicals(tissue: Tissue, chem_names, wall_chem_names, source="the file") -> None:
    """Give a tissue read by :func:`read_leafml` without names (chemicals ``c0, c1, ...``,
    transporters ``tr0, ...``) a model's names, in place; nothing else changes.

    A LeafML file names no chemicals: a VirtualLeaf plugin reads chemical ``i`` as its ``i``-th
    (the Meinhardt plugin: Y, A, H, S), so the counts must match. VirtualLeaf stores one
    transporter per chemical on both sides of every wall, whether its model has wall chemicals or
    not: a model without them takes a file whose transporters are all zero (a non-zero amount
    would be lost, so it is an error). A tissue that already has names keeps them.
    Raises :class:`LeafMLError` (one line naming ``source`` and what differs).
    """
    cn, wn = tuple(chem_names), tuple(wall_chem_names)
    dc = tuple(f"c{i}" for i in range(len(tissue.chem_names)))
    dw = tuple(f"tr{i}" for i in range(len(tissue.wall_chem_names)))
    if tissue.chem_names != dc or tissue.wall_chem_names != dw:
        return
    if len(cn) != len(dc):
        raise LeafMLError(f"{source}: the file has {len(dc)} cell chemicals per cell, the model "
                          f"needs {len(cn)} ({', '.join(cn)})")
    if wn and len(wn) != len(dw):
        raise LeafMLError(f"{source}: the file has {len(dw)} transporters per wall side, the "
                          f"model needs {len(wn)} ({', '.join(wn)})")
    if not wn and dw:
        bad = [k for k, v in tissue.wall_state.items() if np.any(np.asarray(v) != 0)]
        if bad:
            raise LeafMLError(f"{source}: wall {bad[0]} carries non-zero transporters, but the "
                              "model has no wall chemicals (they would be lost)")
        tissue.wall_state = {}
    tissue.chem_names = cn
    tissue.wall_chem_names = wn


# ----------------------------------------------------------------------------------------- write
def _add_par(parent, name, v):
    el = ET.SubElement(parent, "par", name=name)
    if isinstance(v, (list, tuple, np.ndarray)):
        va = ET.SubElement(el, "valarray")
        for x in np.asarray(v, float).ravel():
            ET.SubElement(va, "val", v=_fmt(x))
    elif isinstance(v, (bool, np.bool_)):
        el.set("val", "true" if v else "false")
    elif isinstance(v, (int, np.integer)):
        el.set("val", str(int(v)))
    elif isinstance(v, (float, np.floating)):
        el.set("val", str(int(v)) if name in _INT_PARAMETERS else _fmt(v))
    else:
        el.set("val", str(v))


def write_leafml(path, tissue: Tissue, params: dict | None = None) -> Path:
    """Write ``tissue`` as a LeafML file VirtualLeaf can load (gzip-compressed if ``path`` ends
    in ``.gz``). Returns the path.

    ``params`` (e.g. from ``read_leafml(..., with_params=True)``) becomes the ``<parameter>`` block;
    its ``edge_rest_length`` goes to ``<nodes target_length>`` (default 3.09017). The layout follows
    VirtualLeaf's own writer: nodes, cells with ``<node>``, ``<wall>`` and ``<chem>`` children,
    the boundary polygon, then the walls with ``index`` equal to their position. A wall whose two
    junctions coincide (a lone cell's whole margin) does not exist in VirtualLeaf and is not
    written (its transporters are lost; a warning says so when they are non-zero). Extra per-cell
    fields of ``tissue.cell`` are written as extra ``<cell>`` attributes (VirtualLeaf ignores them).
    """
    path = Path(path)
    params = dict(params or {})
    topo = tissue.topology
    C, nchem = tissue.n_cells, tissue.n_chem
    root = ET.Element("leaf", name=path.name, date=_time.asctime(), simtime=_fmt(tissue.time))
    par_el = ET.SubElement(root, "parameter")
    rest = params.pop("edge_rest_length", 3.09017)
    for k, v in params.items():
        _add_par(par_el, k, v)

    nodes_el = ET.SubElement(root, "nodes", n=str(tissue.n_nodes), target_length=_fmt(rest))
    for i, (x, y) in enumerate(tissue.pos):
        ET.SubElement(nodes_el, "node", x=_fmt(x), y=_fmt(y),
                      fixed="true" if tissue.node_fixed[i] else "false",
                      boundary="true" if topo.node_boundary[i] else "false",
                      sam="true" if tissue.node_sam[i] else "false")

    # VirtualLeaf wall numbering: jaxleaf's wall order, skipping ring walls.
    wn = topo.wall_nodes
    vl_index = np.full(len(topo.wall_keys), -1, np.int64)
    keep = np.nonzero(wn[:, 0] != wn[:, 1])[0] if len(wn) else np.zeros(0, np.int64)
    vl_index[keep] = np.arange(len(keep))
    for w in np.nonzero(vl_index < 0)[0]:
        k = topo.wall_keys[w]
        if np.any(tissue.wall_state.get(k, 0) != 0) or tissue.wall_type.get(k, WALL_NORMAL):
            warnings.warn(f"write_leafml: wall {k} is a closed ring (no junctions); VirtualLeaf "
                          "cannot represent it, its transporters and type are not written",
                          stacklevel=2)

    def ring_walls(hes):
        out = []
        for h in hes:
            v = int(vl_index[topo.he_wall[h]])
            if v >= 0 and v not in out:
                out.append(v)
        return out

    area = tissue.areas()
    margin_cell = np.zeros(C, bool)
    margin_cell[topo.he_cell[topo.he_twin < 0]] = True
    cells_el = ET.SubElement(root, "cells", n=str(C), offsetx="0", offsety="0", magnification="1",
                             base_area=_fmt(tissue.base_area), nchem=str(nchem))
    cf = tissue.cell

    def flag(name, c):
        return "true" if name in cf and cf[name][c] else "false"

    extra = [k for k in cf if k not in _CELL_FLOAT.values() and k not in _CELL_FLAG + _CELL_INT
             and k != "boundary_type" and k not in _CELL_ATTR_ORDER]
    for c in range(C):
        a = {
            "index": str(c), "area": _fmt(area[c]), "target_area": _fmt(cf["target_area"][c]),
            "target_length": _fmt(cf["target_length"][c]),
            "lambda_celllength": _fmt(cf["lambda_length"][c]),
            "stiffness": _fmt(cf["stiffness"][c]) if "stiffness" in cf else "0",
            "fixed": flag("fixed", c), "pin_fixed": flag("pin_fixed", c),
            "at_boundary": "true" if margin_cell[c] else "false",
            "dead": flag("dead", c), "source": flag("source", c),
            "boundary": BOUNDARY_TYPES[int(cf["boundary_type"][c]) if "boundary_type" in cf else 0],
            "div_counter": str(int(cf["div_counter"][c])) if "div_counter" in cf else "0",
            "cell_type": str(int(cf["cell_type"][c])),
        }
        for k in extra:
            v = cf[k][c]
            a[k] = str(int(v)) if np.asarray(v).dtype.kind in "iub" else _fmt(v)
        el = ET.SubElement(cells_el, "cell", a)
        ring = tissue.cells[c]
        for i, n in enumerate(ring):
            ev = tissue.elements.get((n, ring[(i + 1) % len(ring)]))
            if ev is None:
                ET.SubElement(el, "node", n=str(n))
            else:  # as VirtualLeaf2021 writes a node with a WallElement ("nan" when unset)
                ET.SubElement(el, "node", n=str(n), stiffness=_fmt(ev[0]),
                              base_length=_fmt(ev[1]))
        o = topo.offsets
        for v in ring_walls(range(o[c], o[c + 1])):
            ET.SubElement(el, "wall", w=str(v))
        ch = ET.SubElement(el, "chem", n=str(nchem))
        for x in tissue.chem[c]:
            ET.SubElement(ch, "val", v=_fmt(x))

    # The boundary polygon: the outline, its walls in outline order.
    outline = topo.outline.tolist()
    op = tissue.pos[outline] if outline else np.zeros((0, 2))
    oa = 0.5 * np.sum(op[:, 0] * np.roll(op[:, 1], -1) - np.roll(op[:, 0], -1) * op[:, 1])
    bp = ET.SubElement(cells_el, "boundary_polygon", {
        "index": "-1", "area": _fmt(oa), "target_area": "1", "target_length": "0",
        "lambda_celllength": "0", "stiffness": "0", "fixed": "false", "pin_fixed": "false",
        "at_boundary": "false", "dead": "false", "source": "false", "boundary": "None",
        "div_counter": "0", "cell_type": "0"})
    for n in outline:
        ET.SubElement(bp, "node", n=str(n))
    mh = np.nonzero(topo.he_twin < 0)[0]
    he_at = {int(topo.he_node[h]): int(h) for h in mh}
    for v in ring_walls([he_at[n] for n in outline if n in he_at]):
        ET.SubElement(bp, "wall", w=str(v))
    ch = ET.SubElement(bp, "chem", n=str(nchem))
    for _ in range(nchem):
        ET.SubElement(ch, "val", v="0")

    # Walls: c1 = the key's first cell, n1 -> n2 in c1's counter-clockwise order (as VirtualLeaf).
    seg = np.linalg.norm(tissue.pos[topo.he_next] - tissue.pos[topo.he_node], axis=1)
    s0 = topo.he_side == 0
    wlen = np.bincount(topo.he_wall[s0], weights=seg[s0], minlength=len(topo.wall_keys))
    walls_el = ET.SubElement(root, "walls", n=str(len(keep)))
    for w in keep:
        k = topo.wall_keys[w]
        el = ET.SubElement(walls_el, "wall", {
            "index": str(int(vl_index[w])), "c1": str(k[0]), "c2": str(k[1]),
            "n1": str(int(wn[w, 0])), "n2": str(int(wn[w, 1])), "length": _fmt(wlen[w]),
            "viz_flux": "0",
            "wall_type": WALL_TYPE_NAMES[int(tissue.wall_type.get(k, WALL_NORMAL))]})
        s = tissue.wall_state.get(k, np.zeros((2, tissue.n_wall_chem)))
        for side, tag in enumerate(("transporters1", "transporters2")):
            tr = ET.SubElement(el, tag)
            for x in s[side]:
                ET.SubElement(tr, "val", v=_fmt(x))
    ET.SubElement(root, "nodesets", n="0")

    ET.indent(root, space="  ")
    data = b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"
    if path.name.endswith(".gz"):
        data = gzip.compress(data)
    path.write_bytes(data)
    return path
