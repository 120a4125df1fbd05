"""Fit files: reading and validating one (:func:`load_fit`) and building the model, tissue or
recorded growth history it describes (:func:`prepare`); run one with ``jaxleaf fit``
(:mod:`jaxleaf.fitting.cli`).

A fit file is a scene (the sections of :mod:`jaxleaf.scene.scene`: ``[tissue]``, ``[effects]``,
``[chemistry]``, ``[model]``, ``[mechanics]``, ``[growth]``, ``[run]`` ...) plus::

    [fit]
    params = ["D", "aux_breakdown"]      # required: parameters to fit ("D[0]", VirtualLeaf names)
    setting = "auto"                     # "fixed" tissue | "growth" (replay a recorded growth run)
                                         # | "auto": growth when any mechanics/growth effect is on
                                         # | "shape": mechanical parameters from cell shapes
                                         #   (jaxleaf.fitting.shape; data: cell, observable, value)
    loss = "mse"                         # "mse" | "sse" | "log_mse" | "huber" (huber_delta);
                                         # log_mse for multiplicative (relative) noise
    optimizer = "auto"                   # "auto": "lm" (Levenberg-Marquardt) for mse/sse/log_mse
                                         # with <= 12 parameters, else "bfgs" (optimistix) |
                                         # optax: "adam" | "adamw" | "sgd" | "rmsprop" | "adabelief"
    steps = 300                          # at most this many iterations
    gtol = 1e-6                          # converged: scaled gradient |g_i| / H_ii <= gtol and
    xtol = 1e-6                          #   last step <= xtol, in the fitted (log) space
    profile = ["D"]                      # profile-likelihood intervals of 1 or 2 parameters
    profile_points = 13                  #   (profile.png, profile.csv)
    learning_rate = 0.05                 # optax only: peak learning rate
    schedule = "warmup_cosine"           # optax only: "constant" | "warmup_cosine" | "cosine" |
                                         #   "exponential"
    warmup_steps = 15                    # optax only: default 5 % of steps
    end_fraction = 0.01                  # optax only: final learning rate / peak
    clip = 1.0                           # optax only: global-norm gradient clipping (0: off)
    tol = 1e-8                           # optax only: "stalled" when the relative improvement
    patience = 60                        #   over `patience` steps is below tol (max(50, steps//5))
    loss_tol = 0.0                       # optax only: stop once the loss is below this (0: off)
    adjoint = "recursive"                # reverse-mode gradients (BFGS, optax): "recursive"
                                         # (RecursiveCheckpointAdjoint) | "direct"
    starts = 1                           # > 1: multi-start (vmapped), within a factor `spread`
    spread = 5.0
    seed = 0
    uncertainty = true                   # Gauss-Newton standard errors + correlations
    [fit.start]                          # starting values of fitted parameters (default: [model])
    D = 0.4
    [fit.bounds]                         # "positive" (default, log space) | "free" | [lo, hi]
    aux_breakdown = [1e-4, 1.0]          # | {lo = .., hi = .., scale = "log"}
    [fit.initial]                        # initial chemicals after the model's initial conditions:
    auxin = [0.2, 1.0]                   # a number (every cell) or [lo, hi] (uniform, seeded)

    [data]
    file = "data/fit_morphogen.csv"      # CSV (time, cell | x, y, chemical, value[, sigma]) or .npz
                                         # shape fits: CSV (cell | x, y, observable, value[, sigma])

    [synthetic]                          # only read by `python -m jaxleaf.fitting --make-synthetic`
    truth = { D = 2.0, aux_breakdown = 0.05 }
    times = [10.0, 25.0, 50.0]
    chemicals = ["morphogen"]            # default: all
    noise = 0.0                          # relative Gaussian noise
    sigma = false                        # write a sigma column (noise x the true value)
    missing = 0.0                        # fraction of values left out (NaN)
    by_position = false                  # x, y columns instead of cell indices
    seed = 0
    observables = ["area", "aspect_ratio"]  # shape fits: per-cell observables (truth: the
                                         # [mechanics] parameters; no times)

Paths in the file are relative to the fit file; paths given with ``--set`` (``data.file``,
``tissue.snapshot``, ``tissue.leafml``) are relative to the working directory, and errors
in ``--set`` values name ``--set``. The growth setting runs the scene's simulation for
``run.steps`` steps (with the ``[model]`` values) once, records it and replays the chemistry.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from pathlib import Path

import numpy as np

from .errors import FitError
from .forward import record_history
from .optax_loop import SCHEDULES
from .optimise import SOLVERS
from .problem import LOSSES

FIT_KEYS = {
    "params": list, "setting": str, "loss": str, "optimizer": str, "learning_rate": float,
    "schedule": str, "warmup_steps": int, "end_fraction": float, "steps": int, "clip": float,
    "tol": float, "patience": int, "loss_tol": float, "adjoint": str, "starts": int,
    "spread": float, "seed": int, "uncertainty": bool, "huber_delta": float, "start": dict,
    "bounds": dict, "initial": dict, "gtol": float, "xtol": float, "profile": list,
    "profile_points": int,
}
DATA_KEYS = {"file": str}
SYNTHETIC_KEYS = {"truth": dict, "times": list, "chemicals": list, "cells": list, "noise": float,
                  "missing": float, "by_position": bool, "seed": int, "sigma": bool,
                  "observables": list}
#: Keys naming files: given with --set they are relative to the working directory, in the file
#: relative to the file's folder (as jaxleaf run does for the scene's PATH_KEYS).
FIT_PATH_KEYS = ("data.file",)
OPTIMIZERS = SOLVERS
SETTINGS = ("auto", "fixed", "growth", "shape")
FIT_DEFAULTS = dict(setting="auto", loss="mse", optimizer="auto", learning_rate=0.05,
                    schedule="warmup_cosine", warmup_steps=None, end_fraction=0.01, steps=300,
                    clip=1.0, tol=1e-8, patience=None, loss_tol=0.0, adjoint="recursive",
                    starts=1, spread=5.0, seed=0, uncertainty=True, huber_delta=1.0,
                    gtol=1e-6, xtol=1e-6, profile=[], profile_points=13)


@dataclasses.dataclass
class FitConfig:
    """A loaded fit file: the scene, the ``[fit]`` options (defaults filled), the data path and
    the ``[synthetic]`` section."""

    path: Path
    scene: object
    fit: dict
    data_file: Path | None
    synthetic: dict
    raw: dict
    from_set: frozenset = frozenset()  # keys given with --set (errors about them name --set)
    file_raw: dict = dataclasses.field(default_factory=dict)

    def blame(self, e: FitError) -> FitError:
        """``e`` naming ``--set KEY`` when it is about a key given with ``--set``."""
        from ..scene.scene import _blame_set

        k = _blame_set(e, set(self.from_set), self.file_raw)
        return e if k is None else FitError(e.message, f"--set {k}", self.path)


def _suggest(name, allowed) -> str:
    close = difflib.get_close_matches(str(name), sorted(allowed), n=1, cutoff=0.5)
    return (f"did you mean {close[0]!r}? " if close else "") + "allowed: " + ", ".join(
        sorted(allowed))


def _check_section(file, sec: str, given: dict, keys: dict) -> dict:
    if not isinstance(given, dict):
        raise FitError(f"expected a table [{sec}]", sec, file)
    out = {}
    for k, v in given.items():
        if k not in keys:
            raise FitError(f"unknown key; {_suggest(k, keys)}", f"{sec}.{k}", file)
        kind = keys[k]
        ok = (isinstance(v, bool) if kind is bool else
              (isinstance(v, (int, float)) and not isinstance(v, bool)) if kind is float else
              (isinstance(v, int) and not isinstance(v, bool)) if kind is int else
              isinstance(v, kind))
        if not ok:
            raise FitError(f"expected {kind.__name__}, got {type(v).__name__} {v!r}",
                           f"{sec}.{k}", file)
        if kind is float and not math.isfinite(v):
            raise FitError("must be finite", f"{sec}.{k}", file)
        out[k] = float(v) if kind is float else v
    return out


def _choice(file, key, v, allowed):
    if v not in allowed:
        raise FitError(f"{v!r} is not one of {', '.join(allowed)}", key, file)


def load_fit(path, sets=()) -> FitConfig:
    """Read and validate a fit file (and build its scene and tissue). Raises :class:`FitError`
    (one line, naming the file and key)."""
    from ..scene.scene import PATH_KEYS, SceneError, _blame_set, apply_overrides, parse_set

    p = Path(path)
    if not p.is_file():
        raise FitError("no such fit file", None, p)
    try:
        with open(p, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise FitError(f"not valid TOML: {e}", None, p) from None
    except (OSError, UnicodeDecodeError) as e:
        raise FitError(f"cannot read: {e}", None, p) from None
    flat = {}
    for item in sets:
        try:
            k, v = parse_set(item)
        except ValueError as e:
            raise FitError(str(e), "--set", p) from None
        if k in PATH_KEYS + FIT_PATH_KEYS and isinstance(v, str) and v:
            q = Path(v).expanduser()  # typed on the command line: relative to the cwd
            v = str(q if q.is_absolute() else Path.cwd() / q)
        flat[k] = v
    file_raw = raw
    try:
        if flat:
            try:
                raw = apply_overrides(raw, flat, p)
            except SceneError as e:
                raise FitError(e.message, e.key, p) from None
        return dataclasses.replace(_load_fit(p, raw), from_set=frozenset(flat),
                                   file_raw=file_raw)
    except FitError as e:
        k = _blame_set(e, set(flat), file_raw)
        if k is None:
            raise
        raise FitError(e.message, f"--set {k}", p) from None


def _load_fit(p: Path, raw: dict) -> FitConfig:
    from ..scene.scene import ENERGY_EFFECTS, SceneError, load_scene

    base = p.resolve().parent
    fit_raw = raw.pop("fit", None)
    data_raw = raw.pop("data", None)
    syn_raw = raw.pop("synthetic", {})
    if fit_raw is None:
        raise FitError("missing section [fit] (with params = [...])", "fit", p)
    if data_raw is None:
        raise FitError("missing section [data] (with file = \"...\")", "data", p)
    fopt = dict(FIT_DEFAULTS)
    fopt.update(_check_section(p, "fit", fit_raw, FIT_KEYS))
    data = _check_section(p, "data", data_raw, DATA_KEYS)
    syn = _check_section(p, "synthetic", syn_raw, SYNTHETIC_KEYS)
    if "params" not in fopt:
        raise FitError("required: the list of parameters to fit", "fit.params", p)
    if not fopt["params"] or not all(isinstance(x, str) for x in fopt["params"]):
        raise FitError("expected a non-empty list of parameter names", "fit.params", p)
    for key, allowed in (("setting", SETTINGS), ("loss", LOSSES), ("optimizer", OPTIMIZERS),
                         ("schedule", SCHEDULES), ("adjoint", ("recursive", "direct"))):
        _choice(p, f"fit.{key}", fopt[key], allowed)
    for key, lo in (("steps", 1), ("patience", 1), ("starts", 1), ("profile_points", 5)):
        if fopt[key] is not None and fopt[key] < lo:
            raise FitError(f"must be >= {lo}", f"fit.{key}", p)
    if not all(isinstance(x, str) for x in fopt["profile"]) or len(fopt["profile"]) > 2:
        raise FitError("expected a list of one or two fitted parameter names",
                       "fit.profile", p)
    for n in fopt["profile"]:
        if n not in fopt["params"]:
            raise FitError(f"{n!r} is not fitted; allowed: {', '.join(fopt['params'])}",
                           "fit.profile", p)
    if fopt["loss"] == "huber" and fopt["optimizer"] == "lm":
        raise FitError("'lm' needs a least-squares loss (mse, sse, log_mse); use 'bfgs' or "
                       "'auto' with loss = 'huber'", "fit.optimizer", p)
    for key in ("learning_rate", "spread", "gtol", "xtol"):
        if fopt[key] <= 0:
            raise FitError("must be > 0", f"fit.{key}", p)
    if "file" not in data:
        raise FitError("required: the data file (CSV or .npz)", "data.file", p)
    dfile = Path(data["file"]).expanduser()
    dfile = dfile if dfile.is_absolute() else base / dfile
    # The scene: every other section; tissue file paths relative to the fit file.
    tissue = dict(raw.get("tissue", {}))
    for k in ("snapshot", "leafml"):
        if isinstance(tissue.get(k), str) and not Path(tissue[k]).expanduser().is_absolute():
            tissue[k] = str(base / tissue[k])
    if tissue:
        raw["tissue"] = tissue
    eff = raw.setdefault("effects", {}).get("enabled")
    if fopt["setting"] == "shape":
        if eff is not None and not any(e in ENERGY_EFFECTS for e in eff):
            raise FitError(f"a shape fit needs energy terms: one of {', '.join(ENERGY_EFFECTS)}",
                           "effects.enabled", p)
        if eff is None:
            raw["effects"]["enabled"] = ["area", "wall_springs"]
    elif eff is not None and "chemistry" not in eff:
        raise FitError("a fit needs the effect 'chemistry' (or fit.setting = \"shape\" for "
                       "mechanical parameters)", "effects.enabled", p)
    elif eff is None:
        raw["effects"]["enabled"] = ["chemistry"]
    try:
        scene = load_scene(raw)
    except SceneError as e:
        raise FitError(e.message, e.key, p) from None
    return FitConfig(path=p, scene=scene, fit=fopt, data_file=dfile, synthetic=syn, raw=raw)


def _setting(cfg: FitConfig) -> str:
    s = cfg.fit["setting"]
    if s != "auto":
        return s
    sc = cfg.scene
    moving = sc.mechanics_options() is not None or sc.topology_options() is not None or \
        sc.growth_rule() is not None
    return "growth" if moving else "fixed"


def _apply_initial(cfg: FitConfig, tissue) -> None:
    init = cfg.fit.get("initial", {})
    rng = np.random.default_rng(cfg.fit["seed"])
    names = list(tissue.chem_names)
    for name, v in init.items():
        key = f"fit.initial.{name}"
        if name not in names:
            raise FitError(f"unknown chemical; the model has {', '.join(names)}", key, cfg.path)
        j = names.index(name)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            tissue.chem[:, j] = float(v)
        elif isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
            tissue.chem[:, j] = rng.uniform(float(v[0]), float(v[1]), tissue.n_cells)
        else:
            raise FitError("expected a number or [lo, hi]", key, cfg.path)


def prepare(cfg: FitConfig, progress: bool = False):
    """The model, the tissue (fixed setting) or recorded :class:`GrowthHistory`, and the
    :class:`Chemistry` of a loaded fit file."""
    scene = cfg.scene
    tissue = scene.initial_tissue()
    chem = scene.chemistry(tissue)
    _apply_initial(cfg, tissue)
    if _setting(cfg) == "fixed":
        chem.bind(tissue)
        return chem.model, tissue, chem
    sim = scene.simulation(tissue)
    history = record_history(sim, scene.steps, scene.max_cells, progress=progress)
    return sim.chemistry.model, history, sim.chemistry


def _shape_inputs(cfg: FitConfig):
    """Tissue, mechanical parameters (the starting values) and Hamiltonian of a shape fit."""
    from ..mechanics.energy import Hamiltonian

    sc = cfg.scene
    opts = sc.mechanics_options()
    if opts.element_rule != "per_element":
        # a shape fit polishes to the minimum of the energy; the per-corner rule has none
        raise FitError(f"{opts.element_rule!r} has no energy to minimise (its corner dH is the "
                       "change of no energy); a shape fit needs element_rule = \"per_element\"",
                       "mechanics.element_rule", sc.path)
    ham = Hamiltonian.from_names(opts.terms, opts.element_rule)
    return sc.initial_tissue(), sc.mech_params(), ham
