"""Synthetic data: observations generated from known parameter values, for testing a fit's
recovery and for the shipped fit files (their ``[synthetic]`` section: true values, times, noise,
seed): ``python -m jaxleaf.fitting --make-synthetic FIT.toml`` writes the data file of
``FIT.toml`` (:func:`make_synthetic`).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..chemistry.solver import Chemistry, SolverConfig, canonical_model
from ..models._base import AbstractModel
from ..tissue.packing import pack
from .config import FitConfig, _setting, _shape_inputs, load_fit, prepare
from .data import centroids, write_data_csv
from .errors import FitError
from .forward import FixedTissue, GrowthHistory, _predict_jit, replay
from .problem import _solver_cfg
from .shape import ShapeModel, synthetic_shape_columns, write_shape_csv


def synthetic_columns(model: AbstractModel, tissue_or_history, times, *, chemicals=None,
                      cells=None, noise: float = 0.0, seed: int = 0, by_position: bool = False,
                      missing: float = 0.0, chemistry: Chemistry | None = None, t0=None,
                      cfg: SolverConfig | None = None, sigma: bool = False) -> dict:
    """Data columns generated from ``model`` (its values are the truth) on a tissue or history.

    ``times``: observation times (for a history: a subset of its step ends); ``chemicals``: names
    (default all); ``cells``: indices (default all live cells at each time); ``noise``: relative
    Gaussian noise (``value * (1 + noise * N(0, 1))``); ``by_position``: write cell centroids
    ``x, y`` instead of indices; ``missing``: fraction of rows given as NaN; ``sigma``: add a
    ``sigma`` column, ``noise`` x the true value (the noise's standard deviation).
    """
    model = canonical_model(model)
    rng = np.random.default_rng(seed)
    names = list(model.cell_chemicals)
    chemicals = names if chemicals is None else list(chemicals)
    times = np.asarray(sorted(set(float(t) for t in times)))
    if isinstance(tissue_or_history, GrowthHistory):
        h = tissue_or_history
        pred, ok = replay(model, h, cfg or SolverConfig())
        pred = np.asarray(pred)
        idx = [int(np.argmin(np.abs(h.times - t))) for t in times]
        ncell = [h.n_cells[i] for i in idx]
        cen = [centroids(h.tissues[max(i - 1, 0)]) for i in idx]
        pred = pred[idx]
    else:
        t = tissue_or_history
        cfg = cfg or _solver_cfg(chemistry, None, None, None, None, None)
        state = pack(t, headroom=1.0)  # a fixed tissue: no padding headroom
        chemistry = chemistry or Chemistry(model)
        src = FixedTissue(state=state, fields=chemistry.fields(t, state.graph.cell_mask.shape[0]),
                          chem0=state.data.chem, wall0=state.data.wall_chem,
                          t0=jnp.asarray(float(t.time if t0 is None else t0)),
                          ts=jnp.asarray(times))
        pred, ok = _predict_jit(model, src, cfg, "recursive")
        pred = np.asarray(pred)
        ncell = [t.n_cells] * len(times)
        cen = [centroids(t)] * len(times)
    if not bool(ok):
        raise FitError("the chemistry solve failed for the synthetic truth", "synthetic")
    cols = {"time": [], "cell": [], "x": [], "y": [], "chemical": [], "value": [], "sigma": []}
    for i, tm in enumerate(times):
        cs = range(ncell[i]) if cells is None else [c for c in cells if c < ncell[i]]
        for c in cs:
            for name in chemicals:
                v = float(pred[i, c, names.index(name)])
                cols["sigma"].append(abs(v) * noise)
                if noise:
                    v *= 1.0 + noise * rng.standard_normal()
                if missing and rng.uniform() < missing:
                    v = math.nan
                cols["time"].append(tm)
                cols["cell"].append(c)
                cols["x"].append(cen[i][c, 0])
                cols["y"].append(cen[i][c, 1])
                cols["chemical"].append(name)
                cols["value"].append(v)
    out = {k: np.asarray(v, object if k == "chemical" else float) for k, v in cols.items()}
    if not (sigma and noise):
        del out["sigma"]
    if by_position:
        del out["cell"]
    else:
        del out["x"], out["y"]
    return out


def _make_synthetic_shape(cfg: FitConfig, out) -> Path:
    syn, p = cfg.synthetic, cfg.path
    if "truth" not in syn:
        raise FitError("[synthetic] needs truth = {...} (mechanical parameters)", "synthetic", p)
    tissue, mech, ham = _shape_inputs(cfg)
    import equinox as eqx

    names = ShapeModel.param_names()
    for k, v in syn["truth"].items():
        if k not in names:
            raise FitError(f"unknown parameter {k!r}; allowed: {', '.join(names)}",
                           "synthetic.truth", p)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            raise FitError(f"{k}: expected a positive number, got {v!r}", "synthetic.truth", p)
        mech = eqx.tree_at(lambda q, k=k: getattr(q, k), mech, float(v))
    try:
        cols = synthetic_shape_columns(tissue, mech, syn.get("observables", ["area"]), ham=ham,
                                       noise=syn.get("noise", 0.0), seed=syn.get("seed", 0),
                                       sigma=syn.get("sigma", False), cells=syn.get("cells"))
    except FitError as e:
        raise e.located(p) from None
    return write_shape_csv(cols, out or cfg.data_file)


def make_synthetic(path, out=None) -> Path:
    """Write the data file of a fit file from its ``[synthetic]`` section (true values in
    ``truth``; the rest of the scene as for the fit). Returns the path written."""
    cfg = load_fit(path)
    syn = cfg.synthetic
    p = cfg.path
    if _setting(cfg) == "shape":
        return _make_synthetic_shape(cfg, out)
    if "truth" not in syn or "times" not in syn:
        raise FitError("[synthetic] needs truth = {...} and times = [...]", "synthetic", p)
    model, source, chem = prepare(cfg)
    params = {}
    for k, v in syn["truth"].items():
        params[k] = v
    try:
        from ..models import get_model

        merged = dict(cfg.scene.data.get("model", {}))
        merged.update(params)
        truth = get_model(model.name).from_params(merged)
    except ValueError as e:
        raise FitError(str(e), "synthetic.truth", p) from None
    times = [float(x) for x in syn["times"]]
    if isinstance(source, GrowthHistory):
        avail = source.times
        for t in times:
            if np.min(np.abs(avail - t)) > 1e-9 * max(1.0, abs(t)):
                raise FitError(f"time {t:g} is not a step end of the growth run (step ends: "
                               f"{', '.join(f'{x:g}' for x in avail[:8])} ...)",
                               "synthetic.times", p)
    try:
        cols = synthetic_columns(truth, source, times, chemicals=syn.get("chemicals"),
                                 cells=syn.get("cells"), noise=syn.get("noise", 0.0),
                                 seed=syn.get("seed", 0), by_position=syn.get("by_position",
                                                                              False),
                                 missing=syn.get("missing", 0.0), chemistry=chem, cfg=chem.cfg,
                                 sigma=syn.get("sigma", False))
    except FitError as e:
        raise e.located(p) from None
    return write_data_csv(cols, out or cfg.data_file)




def main(argv=None) -> int:
    """``python -m jaxleaf.fitting --make-synthetic FIT.toml``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m jaxleaf.fitting",
                                description="Generate the synthetic data of a fit file.")
    p.add_argument("--make-synthetic", metavar="FIT.toml", required=True,
                   help="write the data file of FIT.toml from its [synthetic] section")
    a = p.parse_args(argv)
    from ..precision import enable_x64

    enable_x64()  # the synthetic data are made by float64 solves
    try:
        path = make_synthetic(a.make_synthetic)
    except FitError as e:
        sys.stderr.write(f"jaxleaf: error: {e}\n")
        return 2
    print(f"wrote {path}")
    return 0
