"""Building a scene's objects from resolved settings: the initial tissue (a built-in start, a
snapshot or a LeafML file, parsed once per file version), the chemistry model and
:class:`jaxleaf.chemistry.solver.Chemistry` (imported only when the effect is on), the model's
initial conditions, and the checks of the settings against the built tissue (``run.max_cells``,
the ``[output]`` quantities and colour scale). Every failure is a one-line :class:`SceneError`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..tissue.tissue import Tissue
from .schema import TISSUE_SOURCES, SceneError, _kind_name, _suggest

if TYPE_CHECKING:
    from .scene import Scene


def _build_model(file, data):
    name = data["chemistry"]["model"]
    try:
        from ..models import MODELS, get_model
    except ImportError as e:
        raise SceneError(file, "chemistry.model", f"chemistry is not available ({e})") from None
    if name not in MODELS:
        raise SceneError(file, "chemistry.model",
                         f"unknown model {name!r}; {_suggest(name, MODELS)}")
    cls = get_model(name)
    params = data.get("model", {})
    for k, v in params.items():
        ok = (not isinstance(v, bool) and isinstance(v, (int, float))) or (
            isinstance(v, list) and all(not isinstance(x, bool) and isinstance(x, (int, float))
                                        for x in v))
        if not ok:
            raise SceneError(file, f"model.{k}",
                             f"expected a number or a list of numbers, got {_kind_name(v)}")
        vals = v if isinstance(v, list) else [v]
        if not all(math.isfinite(x) for x in vals):
            raise SceneError(file, f"model.{k}", "must be finite")
    try:
        return cls.from_params(dict(params))
    except (ValueError, TypeError, KeyError) as e:
        msg = str(e).strip("'\"").splitlines()[0] if str(e) else type(e).__name__
        key = next((f"model.{k}" for k in params if repr(k) in msg), "model")
        raise SceneError(file, key, msg) from None


def _build_chemistry(file, data):
    """Model + :class:`Chemistry` from ``[model]`` and ``[chemistry]`` (errors -> SceneError)."""
    model = _build_model(file, data)
    from ..chemistry.solver import Chemistry

    opts = {k: v for k, v in data["chemistry"].items()
            if k not in ("model", "initial_conditions") and v is not None}
    try:
        return Chemistry.from_params(model, opts)
    except (ValueError, TypeError) as e:
        msg = str(e).splitlines()[0]
        key = next((f"chemistry.{k}" for k in opts if k in msg or repr(opts[k]) in msg),
                   "chemistry")
        raise SceneError(file, key, msg) from None


_LEAFML_CACHE: dict = {}


def _read_leafml_cached(read, path) -> Tissue:
    """``read(path)``, parsed once per file version: a screen loads its scene once per member,
    and parsing VirtualLeaf's 293-cell leaf took ~0.1 s of each chemistry-only member's ~0.4 s
    (benchmarks/README.md). Keyed by the file's path, size and modification time; every caller
    gets its own copy."""
    try:
        st = os.stat(path)
        key = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    except OSError:
        return read(path)  # let the reader report it
    if key not in _LEAFML_CACHE:
        if len(_LEAFML_CACHE) >= 8:
            _LEAFML_CACHE.clear()
        _LEAFML_CACHE[key] = read(path)
    return _LEAFML_CACHE[key].copy()


def build_tissue(data: dict, file, base: Path | None = None) -> Tissue:
    """Build the initial tissue of resolved scene settings; per-cell settings applied."""
    from ..tissue import construct as _construct

    t = data["tissue"]
    if "snapshot" in t:
        try:
            from ..io.snapshot import read_snapshot
        except ImportError as e:
            raise SceneError(file, "tissue.snapshot",
                             f"snapshots are not available ({e})") from None
        try:
            tissue = read_snapshot(t["snapshot"])
        except ValueError as e:  # SnapshotError
            raise SceneError(file, "tissue.snapshot", str(e)) from None
    elif "leafml" in t:
        try:
            from ..io.leafml import read_leafml
        except ImportError as e:
            raise SceneError(file, "tissue.leafml", f"LeafML is not available ({e})") from None
        try:
            tissue = _read_leafml_cached(read_leafml, t["leafml"])
        except ValueError as e:  # LeafMLError
            raise SceneError(file, "tissue.leafml", str(e).splitlines()[0]) from None
    else:
        kw = {k: v for k, v in t.items() if k != "start"}
        fn = {"one_cell": _construct.one_cell, "grid": _construct.grid,
              "hex": _construct.hex_tissue, "rectangle": _construct.rectangle}[t["start"]]
        tissue = fn(**kw)
    if "cell_length" in data["effects"]["enabled"]:
        cl = data["cell_length"]
        tissue.cell["target_length"] = np.full(tissue.n_cells, cl["target_length"])
        tissue.cell["lambda_length"] = np.full(tissue.n_cells, cl["lambda_celllength"])
    if "chemistry" in data["effects"]["enabled"]:
        _apply_initial_conditions(data, tissue, file)
    try:
        tissue.validate()
    except ValueError as e:
        key = next((f"tissue.{k}" for k in TISSUE_SOURCES if k in t), "tissue")
        raise SceneError(file, key, f"invalid tissue: {e}") from None
    return tissue


def _apply_initial_conditions(data: dict, tissue: Tissue, file) -> None:
    """Chemistry on: give the tissue the model's chemicals (``chemistry.initial_conditions``,
    default on for a built-in start), or check a file's tissue already carries them."""
    chem = _build_chemistry(file, data)  # validates [model] and [chemistry] completely
    model = chem.model
    ic = data["chemistry"].get("initial_conditions")
    src = next((k for k in ("snapshot", "leafml") if k in data["tissue"]), None)
    if ic is None:
        ic = src is None
    if ic:
        try:
            chem.initial_conditions(tissue, seed=data["run"]["seed"])
        except (ValueError, TypeError, KeyError) as e:
            raise SceneError(file, "chemistry.model",
                             f"initial conditions of {model.name!r} failed: {e}") from None
        return
    if src == "leafml":  # a LeafML file names no chemicals: read them in the model's order
        from ..io.leafml import LeafMLError, name_chemicals

        try:
            name_chemicals(tissue, model.cell_chemicals, model.wall_chemicals,
                           source=Path(data["tissue"]["leafml"]).name)
        except LeafMLError as e:
            raise SceneError(file, "tissue.leafml", str(e)) from None
    want, have = tuple(model.cell_chemicals), tuple(tissue.chem_names)
    wwant, whave = tuple(model.wall_chemicals), tuple(tissue.wall_chem_names)
    if want != have or wwant != whave:
        raise SceneError(file, f"tissue.{src}" if src else "chemistry.initial_conditions",
                         f"the tissue has chemicals {list(have)} / wall chemicals {list(whave)}, "
                         f"model {model.name!r} needs {list(want)} / {list(wwant)}; set "
                         "chemistry.initial_conditions = true to start from the model's")
    for f in model.cell_fields:
        tissue.cell.setdefault(f, np.zeros(tissue.n_cells))


def _check_against_tissue(scene: Scene) -> None:
    run = scene.data["run"]
    n = scene.tissue.n_cells
    if run["max_cells"] and run["max_cells"] <= n:
        raise SceneError(scene.path, "run.max_cells",
                         f"({run['max_cells']}) must exceed the initial tissue's {n} cells "
                         "(or be 0: no limit)")
    out = scene.data["output"]
    from ..io.render import check_quantity

    for key, kind in (("color_by", "cell"), ("walls_by", "wall")):
        v = out[key]
        if kind == "wall" and v == "":
            continue
        try:
            check_quantity(scene.tissue, v, kind)
        except ValueError as e:
            raise SceneError(scene.path, f"output.{key}", str(e)) from None
    from ..io.render import check_scale

    try:
        check_scale(out["cmap"])
    except ValueError as e:
        raise SceneError(scene.path, "output.cmap", str(e)) from None
    if out["vmax_quantile"] > 1:
        raise SceneError(scene.path, "output.vmax_quantile", f"must be > 0 and <= 1 (1: the "
                         f"largest value), got {out['vmax_quantile']:g}")
    if out["scale"] == "log" and out.get("vmin") is not None and not out["vmin"] > 0:
        raise SceneError(scene.path, "output.vmin", f"a log scale needs vmin > 0, got "
                         f"{out['vmin']:g}")
    if out.get("vmin") is not None and out.get("vmax") is not None and out["vmax"] <= out["vmin"]:
        raise SceneError(scene.path, "output.vmax", f"({out['vmax']:g}) must exceed output.vmin "
                         f"({out['vmin']:g})")
