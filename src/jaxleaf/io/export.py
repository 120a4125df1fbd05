"""Exports for analysis and viewing: VTK (ParaView) meshes with time series, and CSV tables.

VTK format choice: meshio (5.3) has no writer for VTK PolyData (``.vtp``), so cells are written as
an UnstructuredGrid (``.vtu``) of ``polygon`` cells, which ParaView shows the same way. meshio
needs one array per cell block, so cells are grouped by polygon size (one block per node count);
the ``cell_index`` data array gives each VTK cell's jaxleaf index. Walls go to a second ``.vtu`` of
``line`` cells, one per wall element, carrying the wall's data (per-side transporters as
``<name>_1`` / ``<name>_2``, side 1 = the wall key's first cell, VirtualLeaf's transporters1).
Coordinates are VirtualLeaf length units, z = 0.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..tissue.tissue import WALL_TYPE_NAMES, Tissue, long_axis, polygon_moments


def _chem_columns(tissue: Tissue, taken) -> list:
    """Column names for the cell chemicals; ``chem_`` prefix only where a name collides."""
    return [n if n not in taken else f"chem_{n}" for n in tissue.chem_names]


def cell_shape(tissue: Tissue) -> dict:
    """Per-cell geometry ``(C,)`` arrays: ``centroid_x``, ``centroid_y``, ``area``, ``length``
    (``4 sqrt(lambda_max / a)``, the major axis for an ellipse; Merks et al. 2011) and
    ``aspect_ratio`` (``sqrt(lambda_max / lambda_min)``, inf for a degenerate cell)."""
    C = tissue.n_cells
    out = {k: np.zeros(C) for k in ("centroid_x", "centroid_y", "area", "length", "aspect_ratio")}
    for c, p in enumerate(tissue.polygons()):
        a, (cx, cy), (mxx, mxy, myy) = polygon_moments(p)
        lmax, _, _ = long_axis(mxx, mxy, myy)
        lmin = mxx + myy - lmax
        out["centroid_x"][c], out["centroid_y"][c], out["area"][c] = cx, cy, a
        out["length"][c] = 4 * np.sqrt(max(lmax, 0.0) / a)
        out["aspect_ratio"][c] = np.sqrt(lmax / lmin) if lmin > 0 else np.inf
    return out


def cell_table(tissue: Tissue) -> list:
    """One dict per cell: ``index, centroid_x, centroid_y, area, length, aspect_ratio, cell_type,
    target_area``, then the other per-cell fields, then one column per chemical."""
    geo = cell_shape(tissue)
    base = ["index", *geo, "cell_type", "target_area"]
    fields = [k for k in tissue.cell if k not in base]
    chem = _chem_columns(tissue, set(base) | set(fields))
    rows = []
    for c in range(tissue.n_cells):
        row = {"index": c, **{k: float(v[c]) for k, v in geo.items()},
               "cell_type": int(tissue.cell["cell_type"][c]),
               "target_area": float(tissue.cell["target_area"][c])}
        row.update({k: tissue.cell[k][c].item() for k in fields})
        row.update({n: float(tissue.chem[c, i]) for i, n in enumerate(chem)})
        rows.append(row)
    return rows


def _wall_lengths(tissue: Tissue) -> np.ndarray:
    topo = tissue.topology
    seg = np.linalg.norm(tissue.pos[topo.he_next] - tissue.pos[topo.he_node], axis=1)
    s0 = topo.he_side == 0  # each element once: from the wall's first cell
    return np.bincount(topo.he_wall[s0], weights=seg[s0], minlength=len(topo.wall_keys))


def wall_table(tissue: Tissue) -> list:
    """One dict per wall (``topology.wall_keys`` order): ``wall, c1, c2, k, n1, n2, length,
    wall_type`` (name), then ``<name>_1, <name>_2`` per transporter (side 1 = ``c1``'s membrane)."""
    topo = tissue.topology
    lengths = _wall_lengths(tissue)
    tr = tissue.wall_chem_array()
    types = tissue.wall_type_array()
    rows = []
    for w, (c1, c2, k) in enumerate(topo.wall_keys):
        row = {"wall": w, "c1": c1, "c2": c2, "k": k, "n1": int(topo.wall_nodes[w, 0]),
               "n2": int(topo.wall_nodes[w, 1]), "length": float(lengths[w]),
               "wall_type": WALL_TYPE_NAMES[types[w]]}
        for i, n in enumerate(tissue.wall_chem_names):
            row[f"{n}_1"], row[f"{n}_2"] = float(tr[w, 0, i]), float(tr[w, 1, i])
        rows.append(row)
    return rows


def _write_csv(path, rows: list, header: list) -> Path:
    path = Path(path)
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=header)
        wr.writeheader()
        wr.writerows(rows)  # floats as repr: the shortest text that reads back exactly
    return path


def write_cell_csv(path, tissue: Tissue) -> Path:
    """Write :func:`cell_table` as CSV (header row, one row per cell)."""
    rows = cell_table(tissue)
    header = list(rows[0]) if rows else ["index"]
    return _write_csv(path, rows, header)


def write_wall_csv(path, tissue: Tissue) -> Path:
    """Write :func:`wall_table` as CSV (header row, one row per wall)."""
    rows = wall_table(tissue)
    header = list(rows[0]) if rows else ["wall", "c1", "c2", "k", "n1", "n2", "length", "wall_type"]
    return _write_csv(path, rows, header)


def _points(tissue: Tissue) -> np.ndarray:
    return np.column_stack([tissue.pos, np.zeros(tissue.n_nodes)])


def write_vtu(path, tissue: Tissue) -> Path:
    """Write the cells as VTK UnstructuredGrid polygons (``.vtu``; see the module docstring).

    Cell data: ``cell_index``, ``area``, ``length``, ``aspect_ratio``, ``target_area``,
    ``cell_type``, the other per-cell fields, and each chemical by name. Point data:
    ``node_fixed``, ``node_boundary``. Points are the tissue's N nodes in index order.
    """
    geo = cell_shape(tissue)
    lens = np.array([len(r) for r in tissue.cells])
    sizes = np.unique(lens)
    groups = [np.nonzero(lens == s)[0] for s in sizes]
    blocks = [("polygon", np.array([tissue.cells[c] for c in g], np.int64)) for g in groups]
    per_cell = {"cell_index": np.arange(tissue.n_cells), "area": geo["area"],
                "length": geo["length"], "aspect_ratio": geo["aspect_ratio"]}
    for k, v in tissue.cell.items():
        v = np.asarray(v)
        per_cell[k] = v.astype(np.uint8) if v.dtype == bool else v  # VTK has no bool arrays
    for i, n in enumerate(_chem_columns(tissue, set(per_cell))):
        per_cell[n] = tissue.chem[:, i]
    cell_data = {k: [v[g] for g in groups] for k, v in per_cell.items()}
    point_data = {"node_fixed": tissue.node_fixed.astype(np.uint8),
                  "node_boundary": tissue.topology.node_boundary.astype(np.uint8)}
    import meshio  # here, not at import: ~0.25 s that a run without VTK output never needs

    meshio.Mesh(_points(tissue), blocks, point_data=point_data, cell_data=cell_data).write(
        path, file_format="vtu")
    return Path(path)


def write_wall_vtu(path, tissue: Tissue) -> Path:
    """Write the walls as VTK ``line`` cells (``.vtu``), one per wall element.

    Cell data per element: ``wall`` (index in ``topology.wall_keys``), ``c1``, ``c2`` (-1 =
    outside), ``wall_type`` (0 normal, 1 aux_source, 2 aux_sink), ``wall_length`` (the whole
    wall's), and ``<name>_1`` / ``<name>_2`` per transporter.
    """
    topo = tissue.topology
    s0 = np.nonzero(topo.he_side == 0)[0]
    w = topo.he_wall[s0]
    lines = np.column_stack([topo.he_node[s0], topo.he_next[s0]]).astype(np.int64)
    wc = np.asarray(topo.wall_cells).reshape(-1, 2)
    data = {"wall": w, "c1": wc[w, 0], "c2": wc[w, 1],
            "wall_type": tissue.wall_type_array()[w], "wall_length": _wall_lengths(tissue)[w]}
    tr = tissue.wall_chem_array()
    for i, n in enumerate(tissue.wall_chem_names):
        data[f"{n}_1"], data[f"{n}_2"] = tr[w, 0, i], tr[w, 1, i]
    cell_data = {k: [v] for k, v in data.items()}
    import meshio  # (see write_vtu)

    mesh = meshio.Mesh(_points(tissue), [("line", lines)], cell_data=cell_data)
    mesh.write(path, file_format="vtu")
    return Path(path)


def write_pvd(path, entries, relative_to=None) -> Path:
    """Write a ParaView time-series collection (``.pvd``) of ``entries = [(time, file), ...]``.

    Files are referenced relative to the ``.pvd``'s folder where possible (so the set can be
    moved as a whole), or to ``relative_to`` (the folder the ``.pvd`` will be moved to). Several
    files at one time (e.g. cells and walls) become parts 0, 1, ...
    """
    path = Path(path)
    base = Path(relative_to).resolve() if relative_to is not None else path.resolve().parent
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    part = {}
    for t, f in entries:
        f = Path(f)
        try:
            ref = os.path.relpath(f.resolve(), base)
        except ValueError:  # another drive (Windows)
            ref = str(f.resolve())
        p = part.get(float(t), 0)
        part[float(t)] = p + 1
        lines.append(
            f'    <DataSet timestep="{float(t)!r}" group="" part="{p}" file={quoteattr(ref)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    path.write_text("\n".join(lines))
    return path
