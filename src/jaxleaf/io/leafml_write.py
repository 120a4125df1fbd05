"""Writing a :class:`Tissue` as a VirtualLeaf LeafML file (see :mod:`jaxleaf.io.leafml` for the
format and conventions; the public names are importable from there)."""

from __future__ import annotations

import gzip
import time as _time
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..tissue.tissue import WALL_NORMAL, WALL_TYPE_NAMES, Tissue
from ._leafml_common import (
    _CELL_ATTR_ORDER,
    _CELL_FLAG,
    _CELL_FLOAT,
    _CELL_INT,
    _INT_PARAMETERS,
    BOUNDARY_TYPES,
    _fmt,
)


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
        # An integer parameter is written without ".0" (VirtualLeaf reads it with toInt); a
        # file's non-integral value (outlinewidth="1.39" in tissue_layout_infect.xml) as it was.
        integral = name in _INT_PARAMETERS and float(v).is_integer()
        el.set("val", str(int(v)) if integral else _fmt(v))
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
    fields of ``tissue.cell`` are written as extra ``<cell>`` attributes (VirtualLeaf ignores them),
    except ``wall_stiffness``, which VirtualLeaf2021 neither writes nor reads (its
    ``Cell::XMLAddCore``, src/GUI/qtxmlwrite.cpp, has no such attribute): a run's per-cell wall
    stiffness is lost in a LeafML file (a snapshot keeps it), and read back as 1, as VirtualLeaf
    does.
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

    # ``wall_stiffness`` (VirtualLeaf2021's CellBase::wall_stiffness) is not written: VirtualLeaf
    # writes no such attribute (src/GUI/qtxmlwrite.cpp ``Cell::XMLAddCore``) and reads none, so
    # a file's cells have VirtualLeaf's default 1 there, and here on reading.
    extra = [k for k in cf if k not in _CELL_FLOAT.values() and k not in _CELL_FLAG + _CELL_INT
             and k not in ("boundary_type", "wall_stiffness") and k not in _CELL_ATTR_ORDER]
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

