"""Snapshots: a whole :class:`Tissue` (plus run state) in one ``.npz``, exact and resumable.

Format (``format_version`` 2), readable with numpy alone (``np.load(path)``; no pickles):

=======================  ======================  ===========================================
array                    shape / dtype           meaning
=======================  ======================  ===========================================
``nodes``                (N, 2) float64          node positions (bitwise, never rounded)
``node_boundary``        (N,) bool               node lies on the outline (derived, for readers)
``node_fixed``           (N,) bool               fixed nodes
``node_sam``             (N,) bool               VirtualLeaf's sam flag
``node_colour``          (N,) int32              checkerboard colours (a resumed run colours alike)
``node_wall_break``      (N,) bool               walls end at the node (``Tissue.wall_break``);
                                                 new in version 2
``cell_offsets``         (C+1,) int64            ring ``c`` is ``cell_nodes[off[c]:off[c+1]]``
``cell_nodes``           (M,) int64              the rings, counter-clockwise
``cell_<name>``          (C,) any                every per-cell field of ``tissue.cell``
                                                 (``cell_type`` is stored as ``cell_type``;
                                                 ``cell_wall_stiffness``: a snapshot without it,
                                                 e.g. an older one, reads with 1 everywhere)
``chem``                 (C, n_chem) float64     cell chemicals; names in ``chem_names`` (str)
``wall_cells``           (W, 2) int64            walls in ``topology.wall_keys`` order, -1 outside
``wall_nodes``           (W, 2) int64            junction nodes, in the first cell's CCW order
``wall_key_k``           (W,) int64              ``k`` of the wall key ``(c1, c2, k)``
``wall_chem``            (W, 2, n_wall_chem)     transporters per side (side 0 = first cell)
``wall_chem_names``      (n_wall_chem,) str
``wall_type``            (W,) int32              0 normal, 1 aux_source, 2 aux_sink
``wall_has_state``       (W,) bool               the wall has an entry in ``tissue.wall_state``
``wall_has_type``        (W,) bool               the wall has an entry in ``tissue.wall_type``
``element_stiffness``    (M,) float64            per directed wall element (the order of
``element_base_length``  (M,) float64            ``cell_nodes``: node -> next node of the ring),
                                                 ``tissue.elements``, NaN = unset; optional (a
                                                 snapshot without them reads as all unset)
``base_area``, ``time``  () float64
``step``                 () int64
``format_version``       () int64
``extra_<key>``          any                     caller's run state (RNG key, counters, ...)
=======================  ======================  ===========================================

Walls are not stored by key: reading re-derives the topology from the rings and checks that it
reproduces ``wall_cells``/``wall_nodes`` (a cheap integrity check), then maps the per-wall rows
back to keys. Entries of ``wall_state``/``wall_type`` whose key is no longer a wall of the tissue
(stale after a topology edit) are not written.

Versions: 1 had no ``node_wall_break`` (walls were the maximal runs of one neighbour); a version-1
file still reads, as a tissue without breaks, which is what it described.
"""

from __future__ import annotations

import dataclasses
import warnings
import zipfile
from pathlib import Path

import numpy as np

from ..errors import SnapshotError as SnapshotError
from ..tissue.tissue import Tissue, derive_topology, element_values
from .atomic import atomic_write

FORMAT_VERSION = 2

# Tissue dataclass fields this format stores; a new public field must be added here (a test checks).
STORED_FIELDS = frozenset(
    {"pos", "cells", "node_fixed", "node_sam", "cell", "chem", "chem_names", "wall_chem_names",
     "wall_state", "wall_type", "base_area", "time", "step", "colour", "elements", "wall_break"}
)

# Tissue fields deliberately not stored: run state of the chemistry (the dilution reference areas,
# which a checkpoint keeps in its ``extra``, scene/checkpoint.py), so snapshot files stay as they
# were before the field existed.
RUN_FIELDS = frozenset({"ref_area"})

_REQUIRED = (
    "format_version", "nodes", "node_fixed", "node_sam", "node_colour", "cell_offsets",
    "cell_nodes", "chem", "chem_names", "wall_cells", "wall_nodes", "wall_chem", "wall_chem_names",
    "wall_type", "wall_has_state", "wall_has_type", "base_area", "time", "step",
)


def _str_array(names) -> np.ndarray:
    return np.asarray(list(names), dtype=np.str_) if len(names) else np.zeros(0, "<U1")


def _cell_key(name: str) -> str:
    return name if name == "cell_type" else f"cell_{name}"


def _snapshot_arrays(tissue: Tissue, extra: dict | None) -> dict:
    unknown = {f.name for f in dataclasses.fields(tissue) if not f.name.startswith("_")}
    unknown -= STORED_FIELDS | RUN_FIELDS
    if unknown:
        warnings.warn(f"write_snapshot: Tissue fields {sorted(unknown)} are not stored",
                      stacklevel=3)
    # fresh: never trust a stale cache
    topo = derive_topology(tissue.cells, tissue.n_nodes, tissue.wall_break)
    keys = topo.wall_keys
    W, nw = len(keys), tissue.n_wall_chem
    wall_chem = np.zeros((W, 2, nw))
    has_state = np.zeros(W, bool)
    has_type = np.zeros(W, bool)
    wall_type = np.zeros(W, np.int32)
    for w, k in enumerate(keys):
        if k in tissue.wall_state:
            wall_chem[w] = tissue.wall_state[k]
            has_state[w] = True
        if k in tissue.wall_type:
            wall_type[w] = tissue.wall_type[k]
            has_type[w] = True
    lens = np.fromiter((len(r) for r in tissue.cells), np.int64, tissue.n_cells)
    offsets = np.zeros(tissue.n_cells + 1, np.int64)
    np.cumsum(lens, out=offsets[1:])
    arrays = {
        "format_version": np.int64(FORMAT_VERSION),
        "nodes": np.asarray(tissue.pos, np.float64),
        "node_boundary": topo.node_boundary,
        "node_fixed": np.asarray(tissue.node_fixed, bool),
        "node_sam": np.asarray(tissue.node_sam, bool),
        "node_colour": np.asarray(tissue.colour, np.int32),
        "node_wall_break": np.asarray(tissue.wall_break, bool),
        "cell_offsets": offsets,
        "cell_nodes": np.fromiter((i for r in tissue.cells for i in r), np.int64, int(offsets[-1])),
        "chem": np.asarray(tissue.chem, np.float64),
        "chem_names": _str_array(tissue.chem_names),
        "wall_cells": np.asarray(topo.wall_cells, np.int64).reshape(W, 2),
        "wall_nodes": np.asarray(topo.wall_nodes, np.int64).reshape(W, 2),
        "wall_key_k": np.array([k[2] for k in keys], np.int64),
        "wall_chem": wall_chem,
        "wall_chem_names": _str_array(tissue.wall_chem_names),
        "wall_type": wall_type,
        "wall_has_state": has_state,
        "wall_has_type": has_type,
        "base_area": np.float64(tissue.base_area),
        "time": np.float64(tissue.time),
        "step": np.int64(tissue.step),
    }
    if tissue.elements:
        arrays["element_stiffness"], arrays["element_base_length"] = element_values(
            tissue.elements, topo, tissue.n_nodes)
    for name, v in tissue.cell.items():
        if name in ("type", "offsets", "nodes"):
            raise ValueError(f"write_snapshot: a per-cell field may not be called {name!r} "
                             "(it would collide with a snapshot array name)")
        arrays[_cell_key(name)] = np.asarray(v)
    for key, v in (extra or {}).items():
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"write_snapshot: extra[{key!r}] is not a numeric or str array "
                            f"({type(v).__name__})")
        arrays[f"extra_{key}"] = a
    return arrays


def write_snapshot(path, tissue: Tissue, extra: dict | None = None) -> Path:
    """Write ``tissue`` (and optional run state ``extra``: name -> array) to ``path`` atomically.

    The file is written to a temporary file in the same directory, flushed to disk and renamed
    over ``path`` (``os.replace``), so a run killed mid-write leaves either the old file or the new
    one, never a partial one. ``path`` is used as given (no ``.npz`` is appended). Returns the path.
    """
    path = Path(path)
    arrays = _snapshot_arrays(tissue, extra)
    atomic_write(path, lambda f: np.savez(f, **arrays), binary=True, fsync=True)
    return path


def _load(path: Path) -> dict:
    try:
        z = np.load(path, allow_pickle=False)
        if not hasattr(z, "files"):  # a bare .npy array
            raise SnapshotError(f"{path}: not a snapshot (a single .npy array, not an .npz)")
        with z:
            return {k: z[k] for k in z.files}
    except SnapshotError:
        raise
    except FileNotFoundError:
        raise SnapshotError(f"{path}: no such file") from None
    except (zipfile.BadZipFile, EOFError) as e:
        raise SnapshotError(f"{path}: truncated or corrupt snapshot ({e})") from None
    except (OSError, ValueError, KeyError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "pickle" in msg:
            msg = "not an .npz archive"
        raise SnapshotError(f"{path}: not a readable snapshot ({msg})") from None


def read_snapshot(path, with_extra: bool = False):
    """Read a snapshot written by :func:`write_snapshot`.

    Returns the :class:`Tissue` (equal to the written one: positions bitwise, rings, every cell
    field with its dtype, chemicals, wall state and types by key, base area, time, step, node
    colours), or ``(tissue, extra)`` with ``with_extra=True`` (``extra`` without the prefix).
    Raises :class:`SnapshotError` (one line naming the file) for an unreadable or inconsistent file.
    """
    path = Path(path)
    z = _load(path)
    missing = [k for k in _REQUIRED if k not in z]
    if missing:
        raise SnapshotError(f"{path}: not a jaxleaf snapshot (missing {', '.join(missing)})")
    version = int(z["format_version"])
    if version > FORMAT_VERSION:
        raise SnapshotError(
            f"{path}: snapshot format {version} is newer than this jaxleaf reads ({FORMAT_VERSION})"
        )

    def bad(what):
        return SnapshotError(f"{path}: corrupt snapshot ({what})")

    pos = z["nodes"]
    if pos.ndim != 2 or pos.shape[1] != 2 or pos.dtype != np.float64:
        raise bad(f"nodes has shape {pos.shape} and dtype {pos.dtype}, expected (N, 2) float64")
    N = len(pos)
    off, flat = z["cell_offsets"], z["cell_nodes"]
    if (off.ndim != 1 or len(off) < 1 or off[0] != 0 or np.any(np.diff(off) < 0)
            or off[-1] != len(flat)):
        raise bad("cell_offsets do not describe cell_nodes")
    if len(flat) and (flat.min() < 0 or flat.max() >= N):
        raise bad(f"cell_nodes refer to nodes outside 0..{N - 1}")
    C = len(off) - 1
    cells = [flat[off[c]:off[c + 1]].tolist() for c in range(C)]
    if version >= 2 and "node_wall_break" not in z:
        raise bad(f"format {version} without node_wall_break")
    # Version 1 had no wall breaks: its walls were the maximal runs of one neighbour.
    wall_break = z["node_wall_break"] if version >= 2 else np.zeros(N, bool)
    for name, arr in (("node_fixed", z["node_fixed"]), ("node_sam", z["node_sam"]),
                      ("node_colour", z["node_colour"]), ("node_wall_break", wall_break)):
        if arr.shape != (N,):
            raise bad(f"{name} has shape {arr.shape}, expected ({N},)")
    cell = {(k if k == "cell_type" else k[5:]): v for k, v in z.items()
            if k.startswith("cell_") and k not in ("cell_offsets", "cell_nodes")}
    for k, v in cell.items():
        if v.shape != (C,):
            raise bad(f"cell_{k} has shape {v.shape}, expected ({C},)")
    chem = z["chem"]
    if chem.ndim != 2 or chem.shape[0] != C or chem.shape[1] != len(z["chem_names"]):
        raise bad(f"chem has shape {chem.shape} for {C} cells and {len(z['chem_names'])} names")
    try:
        topo = derive_topology(cells, N, wall_break.astype(bool))
    except ValueError as e:
        raise bad(f"rings: {e}") from None
    W, nw = len(topo.wall_keys), len(z["wall_chem_names"])
    if (
        z["wall_cells"].shape != (W, 2)
        or not np.array_equal(z["wall_cells"], topo.wall_cells)
        or not np.array_equal(z["wall_nodes"], topo.wall_nodes)
    ):
        raise bad("stored walls differ from the walls derived from the rings")
    if z["wall_chem"].shape != (W, 2, nw):
        raise bad(f"wall_chem has shape {z['wall_chem'].shape}, expected {(W, 2, nw)}")
    keys = topo.wall_keys
    t = Tissue(
        pos=pos,
        cells=cells,
        node_fixed=z["node_fixed"].astype(bool),
        node_sam=z["node_sam"].astype(bool),
        cell=cell,
        chem=chem,
        chem_names=tuple(str(s) for s in z["chem_names"]),
        wall_chem_names=tuple(str(s) for s in z["wall_chem_names"]),
        wall_state={keys[w]: z["wall_chem"][w].copy() for w in np.nonzero(z["wall_has_state"])[0]},
        wall_type={keys[w]: int(z["wall_type"][w]) for w in np.nonzero(z["wall_has_type"])[0]},
        base_area=float(z["base_area"]),
        time=float(z["time"]),
        step=int(z["step"]),
        colour=z["node_colour"].astype(np.int32),
        wall_break=wall_break.astype(bool),
    )
    t.set_topology(topo)
    if "element_stiffness" in z or "element_base_length" in z:
        M = len(flat)
        es = z.get("element_stiffness", np.full(M, np.nan))
        eb = z.get("element_base_length", np.full(M, np.nan))
        if es.shape != (M,) or eb.shape != (M,):
            raise bad(f"element_stiffness/element_base_length have shapes {es.shape}/{eb.shape}, "
                      f"expected ({M},)")
        t.set_element_arrays(es.astype(np.float64), eb.astype(np.float64))
    if with_extra:
        return t, {k[6:]: v for k, v in z.items() if k.startswith("extra_")}
    return t


def tissue_diff(a: Tissue, b: Tissue, atol: float = 0.0) -> list:
    """Human-readable differences between two tissues (empty list = equal).

    Positions, cell fields, chemicals and wall state compare with absolute tolerance ``atol``
    (0 = exact); everything else (rings, names, flags, wall types, dtypes of cell fields) exactly.
    """
    out = []

    def close(x, y):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape:
            return False
        if x.dtype.kind in "fc" or y.dtype.kind in "fc":
            return np.allclose(x, y, rtol=0, atol=atol) if atol else np.array_equal(x, y)
        return np.array_equal(x, y)

    if not close(a.pos, b.pos):
        out.append("positions differ")
    if a.cells != b.cells:
        out.append("rings differ")
    for name in ("node_fixed", "node_sam", "colour", "wall_break"):
        if not np.array_equal(getattr(a, name), getattr(b, name)):
            out.append(f"{name} differs")
    if set(a.cell) != set(b.cell):
        out.append(f"cell fields differ: {sorted(a.cell)} vs {sorted(b.cell)}")
    for k in set(a.cell) & set(b.cell):
        if a.cell[k].dtype != b.cell[k].dtype or not close(a.cell[k], b.cell[k]):
            out.append(f"cell field {k!r} differs")
    if a.chem_names != b.chem_names or a.wall_chem_names != b.wall_chem_names:
        out.append("chemical names differ")
    if not close(a.chem, b.chem):
        out.append("chemicals differ")
    if set(a.wall_state) != set(b.wall_state):
        out.append("wall_state keys differ")
    elif any(not close(a.wall_state[k], b.wall_state[k]) for k in a.wall_state):
        out.append("wall_state values differ")
    if a.wall_type != b.wall_type:
        out.append("wall types differ")
    if set(a.elements) != set(b.elements):
        out.append("wall element keys differ")
    elif any(not close(np.array(a.elements[k]), np.array(b.elements[k]))
             and not np.array_equal(a.elements[k], b.elements[k], equal_nan=True)
             for k in a.elements):
        out.append("wall element values differ")
    for name in ("base_area", "time", "step"):
        if not close(getattr(a, name), getattr(b, name)):
            out.append(f"{name} differs: {getattr(a, name)} vs {getattr(b, name)}")
    return out
