"""Parameter screens: one base scene run over a grid / random / Latin-hypercube sample of scene
parameters and seeds; a tidy table of final-tissue metrics per member, a plot, resumable.

Screen file (TOML; paths relative to the screen file)::

    [screen]
    scene = "../configs/fig2a_stiff_margin.toml"   # the base scene (required)
    method = "grid"            # "grid" (all combinations) | "random" | "lhs" (Latin hypercube)
    n = 16                     # points for random / lhs (grid: the product of the value lists)
    sample_seed = 0            # seed of the random / lhs sample
    seeds = [1, 2]             # run seeds (run.seed): a list, or an int n for 0 .. n-1
    batch_size = 32            # members per batch (one vmapped program each)
    mode = "auto"              # "vmap" (lock-step) | "map" (one after another in one program)
                               # | "auto": map on a CPU, vmap on an accelerator (measured best)
    snapshots = false          # write every member's final tissue to DIR/snapshots/

    [set]                      # scene overrides for every member ("section.key" = value)
    "run.max_cells" = 64

    [parameters]               # the screened scene keys ("section.key"):
    "mechanics.rel_perimeter_stiffness" = [0.5, 1.0, 2.0]               # values (grid)
    "growth.cell_expansion_rate" = { min = 1.0, max = 10.0, n = 4 }     # a range:
                               # n points for the grid; scale = "linear" | "log"; int = true

    [metrics]
    builtin = ["cells", "convexity"]   # default: all of BUILTIN_METRICS
    user = ["mymetrics:tip_width"]     # functions of the final Tissue -> float or {name: float}

    [plot]
    metric = "convexity"       # default: the first metric; x, y: parameters (default the first two)

Members are the sample points times the seeds, numbered in that order (point-major). Batches are
consecutive members with the same static settings (keys like ``mechanics.criterion`` that change
the compiled program split batches), ``batch_size`` at most, so the batching, and with it every
member's result, is the same on one machine and on Dask.

Output directory::

    DIR/screen.toml        the screen as given (a rerun must match it)
    DIR/members/NNNNNN.json  one result row per member, written atomically when it finishes
    DIR/results.csv        the table (also results.parquet when pyarrow is installed): member,
                           parameters, seed, status, stopped ("max_cells": at run.max_cells;
                           "steps": after run.steps; "failed"), steps, metrics; a warning is
                           printed when finished members stopped for different reasons
    DIR/plot.png           heatmap (two parameters) or lines (one parameter) of plot.metric
    DIR/snapshots/NNNNNN.npz final tissues (screen.snapshots)

Rerunning the same screen into the same DIR skips the members that have a row (resume).
``--set section.key=value`` on the command line (``sets`` of :func:`load_screen`) overrides a
scene key for every member after ``[set]``; it is recorded in ``DIR/screen.toml`` (as comments), so
a rerun with other ``--set`` values is refused like a different screen file.
Every problem with a screen file raises :class:`ScreenError`, one line ``FILE: KEY: message``.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import itertools
import json
import math
import os
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write, atomic_write_text

#: Metrics computed from the final tissue by name (``chem_*`` give one column per chemical).
BUILTIN_METRICS = ("cells", "tissue_area", "convexity", "isoperimetric_ratio",
                   "mean_aspect_ratio", "chem_mean", "chem_max", "chem_spread")
METHODS = ("grid", "random", "lhs")
SCREEN_KEYS = {"scene", "method", "n", "sample_seed", "seeds", "batch_size", "mode", "snapshots"}
SECTIONS = {"screen", "set", "parameters", "metrics", "plot"}
#: Scene keys that change the compiled program or the engine objects' structure: members that
#: differ in them run in different batches.
STATIC_PREFIXES = ("effects.", "tissue.", "chemistry.", "run.dtype", "growth.rule",
                   "mechanics.criterion", "mechanics.proposal", "mechanics.max_sweeps",
                   "mechanics.min_sweeps", "mechanics.check_simple")


class ScreenError(ValueError):
    """A screen file is invalid. ``str(err)`` is one line: ``<file>: <key>: <message>``."""

    def __init__(self, file, key: str | None, message: str):
        self.file, self.key, self.message = str(file), key, message
        super().__init__(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")


# ----------------------------------------------------------------------------- the spec
@dataclasses.dataclass(frozen=True)
class Param:
    """One screened scene key: explicit ``values`` or a range ``lo``..``hi`` (``n`` grid points),
    ``scale`` "linear"/"log", ``integer`` values."""

    key: str
    values: tuple | None = None
    lo: float | None = None
    hi: float | None = None
    n: int | None = None
    scale: str = "linear"
    integer: bool = False

    def grid(self) -> list:
        if self.values is not None:
            return list(self.values)
        if self.scale == "log":
            v = np.geomspace(self.lo, self.hi, self.n)
        else:
            v = np.linspace(self.lo, self.hi, self.n)
        return self._cast(v)

    def from_unit(self, u: np.ndarray) -> list:
        """Map uniform ``u`` in [0, 1) to the parameter (values: pick one; range: scale)."""
        if self.values is not None:
            idx = np.minimum((u * len(self.values)).astype(int), len(self.values) - 1)
            return [self.values[i] for i in idx]
        if self.scale == "log":
            v = np.exp(np.log(self.lo) + u * (np.log(self.hi) - np.log(self.lo)))
        else:
            v = self.lo + u * (self.hi - self.lo)
        return self._cast(v)

    def _cast(self, v) -> list:
        if self.integer:
            return [int(round(x)) for x in v]
        return [float(x) for x in v]


@dataclasses.dataclass(frozen=True)
class Member:
    """One run of the screen: ``index`` (row number), parameter values and seed."""

    index: int
    params: tuple  # ((key, value), ...)
    seed: int

    def overrides(self) -> dict:
        return dict(self.params)


@dataclasses.dataclass(frozen=True)
class ScreenSpec:
    """A validated screen (plain data: it travels to Dask workers)."""

    path: str
    scene: str
    params: tuple  # of Param
    method: str
    n: int
    sample_seed: int
    seeds: tuple
    sets: tuple  # ((key, value), ...)
    metrics: tuple
    user_metrics: tuple
    batch_size: int
    mode: str
    snapshots: bool
    plot: tuple  # ((key, value), ...)
    search_path: str = ""
    cli_sets: tuple = ()  # the keys of ``sets`` given on the command line (``--set``)

    @property
    def param_keys(self) -> list:
        return [p.key for p in self.params]

    def points(self) -> list:
        """The sample points: lists of ``(key, value)``."""
        keys = self.param_keys
        if not self.params:
            return [()]
        if self.method == "grid":
            combos = itertools.product(*[p.grid() for p in self.params])
            return [tuple(zip(keys, c)) for c in combos]
        rng = np.random.default_rng(self.sample_seed)
        d = len(self.params)
        if self.method == "random":
            u = rng.random((self.n, d))
        else:  # Latin hypercube: one point in each of n strata per dimension
            u = (np.stack([rng.permutation(self.n) for _ in range(d)], axis=1)
                 + rng.random((self.n, d))) / self.n
        cols = [p.from_unit(u[:, i]) for i, p in enumerate(self.params)]
        return [tuple(zip(keys, row)) for row in zip(*cols)]

    def members(self) -> list:
        out = []
        for pt in self.points():
            for s in self.seeds:
                out.append(Member(index=len(out), params=pt, seed=int(s)))
        return out

    def scene_overrides(self, member: Member) -> dict:
        ov = dict(self.sets)
        ov.update(member.overrides())
        ov["run.seed"] = member.seed
        return ov

    def static_key(self, member: Member) -> tuple:
        return tuple((k, repr(v)) for k, v in member.params
                     if any(k == p or k.startswith(p) for p in STATIC_PREFIXES))

    def batches(self, members: list) -> list:
        """Consecutive members with the same static settings, ``batch_size`` at most."""
        out, cur, key = [], [], None
        for m in members:
            k = self.static_key(m)
            if cur and (k != key or len(cur) >= self.batch_size):
                out.append(cur)
                cur = []
            cur.append(m)
            key = k
        if cur:
            out.append(cur)
        return out


def _check_type(file, key, v, kinds, what):
    if isinstance(v, bool) and bool not in kinds:
        raise ScreenError(file, key, f"expected {what}, got a boolean ({v!r})")
    if not isinstance(v, kinds):
        raise ScreenError(file, key, f"expected {what}, got {type(v).__name__} ({v!r})")
    return v


def _parse_param(file, key: str, v) -> Param:
    k = f"parameters.{key}"
    if "." not in key or not all(key.split(".")):
        raise ScreenError(file, k, "a parameter must name a scene key as \"section.key\" "
                          "(quote it: \"growth.cell_expansion_rate\" = [...])")
    if isinstance(v, list):
        if not v:
            raise ScreenError(file, k, "needs at least one value")
        for x in v:
            if isinstance(x, dict) or (isinstance(x, list) and not all(
                    isinstance(y, (int, float)) and not isinstance(y, bool) for y in x)):
                raise ScreenError(file, k, "values must be numbers, booleans, strings or lists "
                                  "of numbers (vector parameters such as model.D)")
        return Param(key=key, values=tuple(v))
    if isinstance(v, dict):
        allowed = {"min", "max", "n", "scale", "int"}
        for kk in v:
            if kk not in allowed:
                raise ScreenError(file, f"{k}.{kk}", f"unknown key; allowed: "
                                  f"{', '.join(sorted(allowed))}")
        for kk in ("min", "max"):
            if kk not in v:
                raise ScreenError(file, k, f"a range needs {kk} (and max, min; n for a grid)")
            _check_type(file, f"{k}.{kk}", v[kk], (int, float), "a number")
            if not math.isfinite(v[kk]):
                raise ScreenError(file, f"{k}.{kk}", "must be finite")
        lo, hi = float(v["min"]), float(v["max"])
        if hi < lo:
            raise ScreenError(file, k, f"max ({hi:g}) is below min ({lo:g})")
        scale = v.get("scale", "linear")
        if scale not in ("linear", "log"):
            raise ScreenError(file, f"{k}.scale", f"{scale!r} is not allowed; allowed: linear, log")
        if scale == "log" and lo <= 0:
            raise ScreenError(file, f"{k}.min", f"a log scale needs min > 0, got {lo:g}")
        n = v.get("n")
        if n is not None:
            _check_type(file, f"{k}.n", n, (int,), "an integer")
            if n < 1:
                raise ScreenError(file, f"{k}.n", f"must be >= 1, got {n}")
        integer = _check_type(file, f"{k}.int", v.get("int", False), (bool,), "true or false")
        return Param(key=key, lo=lo, hi=hi, n=n, scale=scale, integer=integer)
    raise ScreenError(file, k, "expected a list of values or a range table "
                      "{ min = ..., max = ..., n = ... }")


def load_screen(path, sets: list | tuple = (), **overrides) -> ScreenSpec:
    """Read and validate a screen file (see the module docstring); ``overrides`` replace
    ``[screen]`` keys (e.g. ``batch_size=4``); ``sets`` (``"section.key=value"``, the CLI's
    ``--set``) add scene overrides for every member after the file's ``[set]`` (a file path
    given there is relative to the working directory). The base scene and every parameter's
    extreme values are validated by loading the scene. Raises :class:`ScreenError`."""
    sets_cli = list(sets)
    p = Path(path)
    file = str(p)
    if not p.is_file():
        raise ScreenError(file, None, "no such screen file")
    try:
        with open(p, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ScreenError(file, None, f"not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScreenError(file, None, f"cannot read: {e}") from None
    if "screen" not in raw:
        from .._scene import SCHEMA

        kind = "fit" if "fit" in raw else ("scene" if any(
            k in SCHEMA or k in ("tissue", "model") for k in raw) else None)
        if kind is not None:
            cmd = "fit" if kind == "fit" else "run"
            raise ScreenError(file, None, f"this is a {kind} file, not a screen (no [screen] "
                              f"section); run it with: jaxleaf {cmd} {file}")
    for k, v in raw.items():
        if k not in SECTIONS:
            import difflib

            close = difflib.get_close_matches(k, SECTIONS, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ScreenError(file, k, f"unknown section; {hint}allowed: "
                              f"{', '.join(sorted(SECTIONS))}")
        if not isinstance(v, dict):
            raise ScreenError(file, k, f"expected a table [{k}]")
    scr = dict(raw.get("screen", {}))
    scr.update(overrides)
    for k in scr:
        if k not in SCREEN_KEYS:
            raise ScreenError(file, f"screen.{k}", f"unknown key; allowed: "
                              f"{', '.join(sorted(SCREEN_KEYS))}")
    if "scene" not in scr:
        raise ScreenError(file, "screen.scene", "required: the base scene file")
    scene = _check_type(file, "screen.scene", scr["scene"], (str,), "a file path")
    sp = Path(scene).expanduser()
    sp = sp if sp.is_absolute() else p.resolve().parent / sp
    if not sp.is_file():
        raise ScreenError(file, "screen.scene", f"no such scene file: {sp}")
    method = scr.get("method", "grid")
    if method not in METHODS:
        raise ScreenError(file, "screen.method", f"{method!r} is not allowed; allowed: "
                          f"{', '.join(METHODS)}")
    params = tuple(_parse_param(file, k, v) for k, v in raw.get("parameters", {}).items())
    n = scr.get("n")
    if method == "grid":
        for q in params:
            if q.values is None and q.n is None:
                raise ScreenError(file, f"parameters.{q.key}.n",
                                  "a grid over a range needs n (number of points)")
        n = int(np.prod([len(q.grid()) for q in params])) if params else 1
    else:
        if n is None:
            raise ScreenError(file, "screen.n", f"method {method!r} needs n (number of points)")
        _check_type(file, "screen.n", n, (int,), "an integer")
        if n < 1:
            raise ScreenError(file, "screen.n", f"must be >= 1, got {n}")
    sample_seed = _check_type(file, "screen.sample_seed", scr.get("sample_seed", 0), (int,),
                              "an integer")
    seeds = scr.get("seeds")
    if seeds is None:
        seeds = None
    elif isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ScreenError(file, "screen.seeds", f"must be >= 1, got {seeds}")
        seeds = tuple(range(seeds))
    elif isinstance(seeds, list) and seeds and all(
            isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        seeds = tuple(seeds)
    else:
        raise ScreenError(file, "screen.seeds", "expected a non-empty list of integers or a "
                          "count n (seeds 0 .. n-1)")
    bs = _check_type(file, "screen.batch_size", scr.get("batch_size", 32), (int,), "an integer")
    if bs < 1:
        raise ScreenError(file, "screen.batch_size", f"must be >= 1, got {bs}")
    mode = scr.get("mode", "auto")
    if mode not in ("auto", "vmap", "map"):
        raise ScreenError(file, "screen.mode", f"{mode!r} is not allowed; allowed: auto, vmap, "
                          "map")
    snaps = _check_type(file, "screen.snapshots", scr.get("snapshots", False), (bool,),
                        "true or false")
    sets = dict(raw.get("set", {}))
    for k in sets:
        if "." not in k:
            raise ScreenError(file, f"set.{k}", "an override must name \"section.key\"")
    cli = []
    from .._scene import PATH_KEYS, parse_set

    for item in sets_cli:
        try:
            k, v = parse_set(item)
        except ValueError as e:
            raise ScreenError(file, None, str(e)) from None
        if k in [q.key for q in params]:
            raise ScreenError(file, f"--set {k}", "is a screened parameter ([parameters]); "
                              "it cannot also be set")
        if k == "run.seed":
            raise ScreenError(file, f"--set {k}", "the members' seeds are screen.seeds; set "
                              "those in the screen file instead")
        if k in PATH_KEYS and isinstance(v, str) and v:
            q = Path(v).expanduser()
            v = str(q if q.is_absolute() else Path.cwd() / q)
        sets[k] = v
        cli.append(k)
    # metrics
    mt = raw.get("metrics", {})
    for k in mt:
        if k not in ("builtin", "user"):
            raise ScreenError(file, f"metrics.{k}", "unknown key; allowed: builtin, user")
    builtin = mt.get("builtin", list(BUILTIN_METRICS))
    if not isinstance(builtin, list) or not all(isinstance(x, str) for x in builtin):
        raise ScreenError(file, "metrics.builtin", "expected a list of metric names")
    for x in builtin:
        if x not in BUILTIN_METRICS:
            raise ScreenError(file, "metrics.builtin", f"unknown metric {x!r}; allowed: "
                              f"{', '.join(BUILTIN_METRICS)}")
    user = mt.get("user", [])
    if not isinstance(user, list) or not all(isinstance(x, str) for x in user):
        raise ScreenError(file, "metrics.user", "expected a list of \"module:function\" names")
    search = str(p.resolve().parent)
    for u in user:
        try:
            _user_metric(u, search)
        except ValueError as e:
            raise ScreenError(file, "metrics.user", str(e)) from None
    plot = raw.get("plot", {})
    for k in plot:
        if k not in ("metric", "x", "y"):
            raise ScreenError(file, f"plot.{k}", "unknown key; allowed: metric, x, y")
    for k in ("x", "y"):
        if k in plot and plot[k] not in [q.key for q in params]:
            raise ScreenError(file, f"plot.{k}", f"{plot[k]!r} is not a screened parameter")
    spec = ScreenSpec(path=file, scene=str(sp.resolve()), params=params, method=method,
                      n=int(n), sample_seed=int(sample_seed), seeds=seeds or (),
                      sets=tuple(sets.items()), metrics=tuple(builtin), user_metrics=tuple(user),
                      batch_size=int(bs), mode=mode, snapshots=bool(snaps),
                      plot=tuple(plot.items()), search_path=search, cli_sets=tuple(cli))
    _validate_scenes(spec)
    return spec


def _validate_scenes(spec: ScreenSpec) -> ScreenSpec:
    """Load the base scene with the overrides, then with each parameter's extreme values, so a
    value the scene rejects is reported before anything runs."""
    from .._scene import SceneError, load_scene

    try:
        base = load_scene(spec.scene, **dict(spec.sets))
    except SceneError as e:
        if e.key in spec.cli_sets:
            raise ScreenError(spec.path, f"--set {e.key}", e.message) from None
        raise ScreenError(spec.path, "set" if spec.sets else "screen.scene", str(e)) from None
    if not spec.seeds:
        object.__setattr__(spec, "seeds", (base.seed,))
    for q in spec.params:
        vals = q.grid() if (q.values is not None or q.n) else q._cast([q.lo, q.hi])
        cands = {repr(v): v for v in (vals if q.values is not None else [vals[0], vals[-1]])}
        for v in cands.values():
            ov = dict(spec.sets)
            ov[q.key] = v
            try:
                load_scene(spec.scene, **ov)
            except SceneError as e:
                raise ScreenError(spec.path, f"parameters.{q.key}",
                                  f"value {v!r}: {e.key or ''}: {e.message}".replace(": : ", ": ")
                                  ) from None
    return spec


# ----------------------------------------------------------------------------- metrics
def _user_metric(name: str, search_path: str = ""):
    mod, _, fn = name.partition(":")
    if not mod or not fn:
        raise ValueError(f"{name!r}: expected \"module:function\"")
    added = False
    if search_path and search_path not in sys.path:
        sys.path.insert(0, search_path)
        added = True
    try:
        m = importlib.import_module(mod)
    except ImportError as e:
        raise ValueError(f"{name!r}: cannot import module {mod!r} ({e})") from None
    finally:
        if added:
            sys.path.remove(search_path)
    f = getattr(m, fn, None)
    if not callable(f):
        raise ValueError(f"{name!r}: module {mod!r} has no function {fn!r}")
    return f


def tissue_metrics(tissue, names=BUILTIN_METRICS, user=(), search_path: str = "") -> dict:
    """The screen's metrics of a tissue: built-ins by name (see :data:`BUILTIN_METRICS`;
    ``chem_mean``/``chem_max``/``chem_spread`` give ``<chemical>_mean`` etc., spread = max - min
    over cells) and user functions ``"module:function"`` (tissue -> float or {name: float})."""
    from .._stats import stats

    s = stats(tissue)
    out: dict[str, Any] = {}
    for n in names:
        if n in ("chem_mean", "chem_max", "chem_spread"):
            c = np.asarray(tissue.chem)
            for i, cn in enumerate(tissue.chem_names):
                col = c[:, i] if c.size else np.zeros(0)
                f = {"chem_mean": np.mean, "chem_max": np.max,
                     "chem_spread": lambda x: np.max(x) - np.min(x)}[n]
                v = f(col) if col.size else np.nan
                out[f"{cn}_{n[5:]}"] = float(v)
        else:
            out[n] = s.get(n, float("nan"))
    for u in user:
        f = _user_metric(u, search_path)
        v = f(tissue)
        name = u.partition(":")[2]
        if isinstance(v, dict):
            out.update({str(k): _num(x) for k, x in v.items()})
        else:
            out[name] = _num(v)
    return out


def _num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return str(x)


# ----------------------------------------------------------------------------- running a batch
def run_batch(spec: ScreenSpec, members: list, out: str | None = None, on_row=None) -> list:
    """Run ``members`` (one batch) and return their result rows (dicts). ``on_row(row)`` is
    called as each member finishes; with ``out``, final snapshots go to ``out/snapshots`` when
    ``spec.snapshots``. Works the same in the client and on a Dask worker."""
    from .._batch import BatchSimulation
    from .._scene import load_scene

    t0 = time.perf_counter()
    mode = spec.mode
    if mode == "auto":
        import jax

        mode = "map" if jax.default_backend() == "cpu" else "vmap"
        spec = dataclasses.replace(spec, mode=mode)
    rows = {}

    def build(make, items):
        """``make(item)`` for each (member, item); a member whose build raises gets its row."""
        done = []
        for m, x in items:
            try:
                done.append((m, make(x)))
            except Exception as e:  # noqa: BLE001  (validated up front; report, don't crash)
                rows[m.index] = _row(spec, m, f"failed: {type(e).__name__}: {e}", {}, 0, 0.0)
        return done

    loaded = build(lambda m: load_scene(spec.scene, **spec.scene_overrides(m)),
                   [(m, m) for m in members])
    scenes = [sc for _, sc in loaded]
    if loaded and _chemistry_only(scenes):  # one solve per member: no Simulation needed
        rows.update(_run_chemistry_only(spec, [m for m, _ in loaded], scenes, out, on_row))
    elif loaded:
        built = build(lambda sc: (sc, sc.simulation()), loaded)
        live = [m for m, _ in built]
        scenes, sims = [sc for _, (sc, _) in built], [sim for _, (_, sim) in built]
        if sims:
            batch = BatchSimulation(sims, mode=spec.mode)

            def finish(b, j):
                m = live[j]
                st = b.status[j]
                met = {}
                if st.status == "ok":
                    met = _metrics_or_fail(spec, b.sims[j].tissue)
                    if isinstance(met, str):
                        st.status, st.message, met = "failed", met, {}
                    elif out is not None and spec.snapshots:
                        _write_snapshot(out, m, b.sims[j].tissue)
                sc, t = scenes[j], b.sims[j].tissue
                why = ("max_cells" if sc.max_cells and t.n_cells >= sc.max_cells else "steps")
                row = _row(spec, m, st.label, met, st.steps, st.wall_s, why)
                rows[m.index] = row
                if on_row is not None:
                    on_row(row)

            batch.run([sc.steps for sc in scenes], [sc.max_cells for sc in scenes],
                      on_finish=finish)
    for r in rows.values():
        r.setdefault("wall_s", time.perf_counter() - t0)
    return [rows[m.index] for m in members]


def _chemistry_only(scenes) -> bool:
    """Chemistry on a fixed tissue (no mechanics, growth, division or yielding) with one tissue
    geometry for all members: one vmapped solve instead of growth steps."""
    s0 = scenes[0]
    if not s0.enabled("chemistry") or s0.mechanics_options() is not None:
        return False
    if s0.topology_options() is not None or s0.growth_rule() is not None:
        return False
    t0 = s0.tissue
    return all(np.array_equal(s.tissue.pos, t0.pos) and s.tissue.cells == t0.cells
               for s in scenes[1:])


def _run_chemistry_only(spec, members, scenes, out, on_row) -> dict:
    """``run.steps * chemistry.rd_dt`` integrated in one solve per member (all members in one
    program); agrees with the stepwise run to solver tolerance (a fixed geometry has no
    dilution). ``chemistry.max_steps`` then bounds the steps of the whole solve."""
    import jax.numpy as jnp

    from .._batch import integrate_batch
    from .._state import pack, unpack_into

    t_start = time.perf_counter()
    tissues = [sc.initial_tissue() for sc in scenes]
    time0 = float(tissues[0].time)
    chems = [sc.chemistry(t) for sc, t in zip(scenes, tissues)]
    dtype = jnp.float32 if scenes[0].data["run"]["dtype"] == "float32" else jnp.float64
    state = pack(tissues[0], None, dtype, headroom=1.0)  # fixed tissue
    C = state.cell_mask.shape[0]
    Wc = state.wall_chem.shape
    chem = np.zeros((len(members),) + state.chem.shape)
    wchem = np.zeros((len(members),) + Wc)
    for i, t in enumerate(tissues):
        chem[i, : t.n_cells] = t.chem
        if t.n_wall_chem:
            wchem[i, : len(t.topology.wall_keys)] = t.wall_chem_array()
    fields = [c.fields(C) for c in chems]
    fields = {k: np.stack([np.asarray(f[k]) for f in fields]) for k in fields[0]}
    c0 = chems[0]
    cfg = c0.cfg
    t1 = [float(t.time) + sc.steps * c.rd_dt for t, sc, c in zip(tissues, scenes, chems)]
    if len(set(t1)) > 1:  # run.steps / rd_dt screened: end times differ
        t1v = None
    else:
        t1v = t1[0]
    rows = {}
    if t1v is None:
        groups = {}
        for i, v in enumerate(t1):
            groups.setdefault(v, []).append(i)
    else:
        groups = {t1v: list(range(len(members)))}
    for tv, idx in groups.items():
        sol = integrate_batch([chems[i].model for i in idx], state, tv, t0=time0,
                              chem=chem[idx], wall_chem=wchem[idx],
                              fields={k: v[idx] for k, v in fields.items()}, mode=spec.mode,
                              solver=cfg.solver, rtol=cfg.rtol, atol=cfg.atol,
                              max_steps=cfg.max_steps, convention=cfg.convention, dt0=c0.dt0)
        ok = np.asarray(sol.ok)
        sc_chem, sc_w = np.asarray(sol.chem), np.asarray(sol.wall_chem)
        wall = (time.perf_counter() - t_start) / len(members)
        for k, i in enumerate(idx):
            m, t = members[i], tissues[i]
            steps = scenes[i].steps
            if ok[k]:
                import equinox as eqx

                st = eqx.tree_at(lambda s: (s.chem, s.wall_chem, s.time), state,
                                 (jnp.asarray(sc_chem[k]), jnp.asarray(sc_w[k]),
                                  jnp.asarray(tv, state.time.dtype)))
                unpack_into(st, t)
                t.step = int(t.step) + steps
                met = _metrics_or_fail(spec, t)
                status = met if isinstance(met, str) else "ok"
                met = {} if isinstance(met, str) else met
                if status == "ok" and out is not None and spec.snapshots:
                    _write_snapshot(out, m, t)
            else:
                import diffrax

                res = diffrax.RESULTS[_member_result(sol, k)]
                bad = ~np.isfinite(sc_chem[k][: t.n_cells])
                status = (f"failed: ChemistryError: chemistry solve failed over t = "
                          f"{time0:g} .. {tv:g}: {res or 'non-finite values'}"
                          + (f"; non-finite values in cells "
                             f"{sorted(set(np.nonzero(bad)[0].tolist()))[:10]}"
                             if bad.any() else "")
                          + "; try solver='kvaerno5' (stiff), a larger max_steps or smaller rates")
                met, steps = {}, 0
            row = _row(spec, m, status, met, steps, wall, "steps")
            rows[m.index] = row
            if on_row is not None:
                on_row(row)
    return rows


def _member_result(sol, k):
    import jax

    return jax.tree.map(lambda x: x[k], sol.result)


def _metrics_or_fail(spec, tissue):
    try:
        return tissue_metrics(tissue, spec.metrics, spec.user_metrics, spec.search_path)
    except Exception as e:  # noqa: BLE001  (a user metric's failure is that member's status)
        return f"failed: metric: {type(e).__name__}: {e}"


#: Why a member stopped (the ``stopped`` column): its cell limit, its step count, or a failure.
STOPPED = ("max_cells", "steps", "failed")


def _row(spec, m: Member, status: str, metrics: dict, steps: int, wall_s: float,
         stopped: str | None = None) -> dict:
    row = {"member": m.index}
    row.update(dict(m.params))
    row["seed"] = m.seed
    row["status"] = status.replace("\n", " ")
    row["stopped"] = stopped if status == "ok" and stopped else "failed"
    row["steps"] = int(steps)
    row.update(metrics)
    row["wall_s"] = float(wall_s)
    return row


def stopped_warning(rows: list) -> str | None:
    """A warning when the members that finished stopped for different reasons (some at their
    cell limit, some at their step count): their final tissues differ in size, so metrics of
    shape mix size with shape. ``None`` when they all stopped alike."""
    counts = {}
    for r in rows:
        if r.get("status") == "ok" and r.get("stopped") in ("max_cells", "steps"):
            counts[r["stopped"]] = counts.get(r["stopped"], 0) + 1
    if len(counts) < 2:
        return None
    return (f"members stopped for different reasons ({counts['max_cells']} at run.max_cells, "
            f"{counts['steps']} after run.steps): their tissues differ in size, so compare "
            "metrics with care (the table's 'stopped' column says which)")


def _write_snapshot(out, m: Member, tissue) -> None:
    from .._snapshot import write_snapshot

    d = Path(out) / "snapshots"
    d.mkdir(parents=True, exist_ok=True)
    extra = {"seed": np.asarray(m.seed), "member": np.asarray(m.index)}
    write_snapshot(d / f"{m.index:06d}.npz", tissue, extra=extra)


# ----------------------------------------------------------------------------- the output dir
class ResultStore:
    """``DIR/members/NNNNNN.json``: one row per finished member (atomic writes)."""

    def __init__(self, out: Path, spec: ScreenSpec):
        self.out = Path(out)
        self.dir = self.out / "members"
        self.spec = spec

    def prepare(self) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise ScreenError(self.spec.path, "--out", f"{out} exists and is not a directory")
        if out.is_dir() and any(out.iterdir()) and not (out / "screen.toml").is_file():
            raise ScreenError(self.spec.path, "--out", f"{out} is a non-empty directory that is "
                              "not a jaxleaf screen; choose another --out")
        text = Path(self.spec.path).read_text()
        if self.spec.cli_sets:  # part of what the results are of (comments: still a screen)
            sets = dict(self.spec.sets)
            text += "\n# jaxleaf screen --set (command line):\n" + "".join(
                f"#   {k}={sets[k]!r}\n" for k in self.spec.cli_sets)
        if (out / "screen.toml").is_file() and (out / "screen.toml").read_text() != text:
            raise ScreenError(self.spec.path, "--out", f"{out} holds results of a different "
                              "screen (file or --set); choose another --out (or delete it)")
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "screen.toml", text)

    def done(self, members: list) -> dict:
        """Rows already stored for ``members`` (checked against their parameters and seed)."""
        rows = {}
        for m in members:
            p = self.dir / f"{m.index:06d}.json"
            if not p.is_file():
                continue
            try:
                row = json.loads(p.read_text())
            except (OSError, ValueError):
                continue  # a damaged row is rerun
            same = row.get("seed") == m.seed and all(
                _same(row.get(k), v) for k, v in m.params)
            if not same:
                raise ScreenError(self.spec.path, "--out", f"{p} does not match member "
                                  f"{m.index} of this screen; choose another --out")
            rows[m.index] = row
        return rows

    def add(self, row: dict) -> None:
        atomic_write_text(self.dir / f"{row['member']:06d}.json", json.dumps(row, default=_num))


def _same(a, b) -> bool:
    if isinstance(b, float) and isinstance(a, (int, float)):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0) or a == b
    return a == b


def write_table(rows: list, out: Path) -> list:
    """``results.csv`` (+ ``results.parquet`` with pyarrow); returns the paths written."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    def write_csv(f):
        w = csv.DictWriter(f, cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in cols})

    paths = [atomic_write(out / "results.csv", write_csv)]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    table = pa.table({k: [r.get(k) for r in rows] for k in cols})  # missing metrics: null
    atomic_write(out / "results.parquet", lambda f: pq.write_table(table, f), binary=True)
    paths.append(out / "results.parquet")
    return paths


def plot_results(rows: list, spec: ScreenSpec, path: Path, metric: str | None = None):
    """Heatmap of ``metric`` over two parameters (mean over seeds; random/lhs: a scatter), or
    lines over one parameter (one line per seed and the mean). Failed members are left blank."""
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend alone

    plot = dict(spec.plot)
    keys = spec.param_keys
    skip = {"member", "seed", "status", "steps", "wall_s"} | set(keys)
    mcols = [k for r in rows for k in r if k not in skip]
    metric = metric or plot.get("metric") or (mcols[0] if mcols else None)
    fig = Figure(figsize=(5.5, 4.2), dpi=100)
    ax = fig.subplots()
    ok = [r for r in rows if r.get("status") == "ok"]

    def hv(v):  # vector parameters (lists) plot as categories
        return str(v) if isinstance(v, list) else v

    def uniq(k):
        vals = list(dict.fromkeys(hv(r[k]) for r in rows))
        return sorted(vals) if all(isinstance(v, (int, float)) for v in vals) else vals

    def label(v):
        return f"{v:g}" if isinstance(v, float) else str(v)

    def val(r):
        v = r.get(metric)
        return float(v) if isinstance(v, (int, float)) else np.nan

    if metric is None or not keys:
        ax.text(0.5, 0.5, "nothing to plot", ha="center")
    elif len(keys) == 1 or plot.get("y") is None and len(keys) == 1:
        x = plot.get("x", keys[0])
        xs = uniq(x)
        numeric = all(isinstance(v, (int, float)) for v in xs)
        pos = {v: (v if numeric else i) for i, v in enumerate(xs)}
        for s in sorted({r["seed"] for r in rows}):
            pts = sorted((pos[hv(r[x])], val(r)) for r in ok if r["seed"] == s)
            if pts:
                ax.plot(*zip(*pts), "o-", alpha=0.5, lw=1, label=f"seed {s}")
        xo = [v for v in xs if any(hv(r[x]) == v for r in ok)]
        mean = [np.nanmean([val(r) for r in ok if hv(r[x]) == v]) for v in xo]
        if xo:
            ax.plot([pos[v] for v in xo], mean, "k-", lw=2.5, label="mean")
        if not numeric:
            ax.set_xticks(range(len(xs)), [label(v) for v in xs], rotation=30, fontsize=7)
        ax.set_xlabel(x)
        ax.set_ylabel(metric)
        ax.legend(fontsize=7)
    else:
        x = plot.get("x", keys[0])
        y = plot.get("y", next(k for k in keys if k != x))
        if spec.method == "grid":
            xs, ys = uniq(x), uniq(y)
            grid = np.full((len(ys), len(xs)), np.nan)
            for i, yv in enumerate(ys):
                for j, xv in enumerate(xs):
                    v = [val(r) for r in ok if hv(r[x]) == xv and hv(r[y]) == yv]
                    if v and np.isfinite(v).any():
                        grid[i, j] = np.nanmean(v)
            im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto",
                           cmap="viridis")
            ax.set_xticks(range(len(xs)), [label(v) for v in xs], rotation=45, fontsize=7)
            ax.set_yticks(range(len(ys)), [label(v) for v in ys], fontsize=7)
        else:
            im = ax.scatter([r[x] for r in ok], [r[y] for r in ok], c=[val(r) for r in ok],
                            cmap="viridis", s=40)
        fig.colorbar(im, ax=ax, label=metric)
        ax.set_xlabel(x)
        ax.set_ylabel(y)
    n_bad = len(rows) - len(ok)
    ax.set_title(f"{Path(spec.path).stem}: {metric}" + (f" ({n_bad} not ok)" if n_bad else ""),
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


# ----------------------------------------------------------------------------- progress
class MemberProgress:
    """Members done / total with elapsed time and ETA: a bar on a terminal (and in a Jupyter
    notebook), lines otherwise."""

    def __init__(self, total: int, skipped: int = 0, stream=None, enabled: bool = True):
        self.total, self.skipped, self.done = total, skipped, skipped
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        from .._runner import _notebook_stream  # a Jupyter cell redraws on "\r" too

        self.tty = enabled and ((hasattr(self.stream, "isatty") and self.stream.isatty())
                                or _notebook_stream(self.stream))
        self.t0 = time.perf_counter()
        self.bad = 0

    @staticmethod
    def _fmt(s: float) -> str:
        s = int(round(s))
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else \
            f"{s // 60}:{s % 60:02d}"

    def update(self, row: dict) -> None:
        self.done += 1
        self.bad += row.get("status") != "ok"
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        new = self.done - self.skipped
        eta = el / new * (self.total - self.done) if new else 0.0
        msg = (f"{self.done}/{self.total} members  {self.bad} not ok  {self._fmt(el)} elapsed  "
               f"ETA {self._fmt(eta)}")
        if self.tty:
            n = int(28 * self.done / max(self.total, 1))
            self.stream.write(f"\r[{'#' * n}{'.' * (28 - n)}] {msg}   ")
        else:
            self.stream.write(msg + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ----------------------------------------------------------------------------- the driver
@dataclasses.dataclass
class ScreenResult:
    """Outcome of :func:`screen`: ``rows`` (one dict per member, in member order), ``out``,
    ``table`` (paths), ``plot`` (path or None), ``ran`` / ``skipped`` member counts."""

    rows: list
    out: Path | None
    table: list
    plot: Path | None
    ran: int
    skipped: int
    spec: ScreenSpec


def _usable_cores() -> list:
    return (sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else list(range(os.cpu_count() or 1)))


HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def use_host_devices(n: int | None = None) -> int:
    """Ask XLA for ``n`` CPU devices (default: one per usable core), so that a batch on a CPU is
    sharded over the cores in this one process (:class:`jaxleaf.BatchSimulation`,
    :func:`jaxleaf.integrate_batch`: each device maps over its own members). Only possible before
    JAX starts its backends; leaves a device count the user set in ``XLA_FLAGS`` alone. Returns
    the count asked for, or 0 where nothing was changed. ``jaxleaf screen`` calls it when it runs
    the batches itself (no ``--scheduler``): measured in benchmarks/README.md."""
    flags = os.environ.get("XLA_FLAGS", "")
    n = len(_usable_cores()) if n is None else int(n)
    if n < 2 or HOST_DEVICES_FLAG in flags:
        return 0
    try:
        from jax._src import xla_bridge

        if getattr(xla_bridge, "_backends", None):  # started already: the flag would be ignored
            return 0
    except ImportError:
        return 0
    os.environ["XLA_FLAGS"] = f"{flags} {HOST_DEVICES_FLAG}={n}".strip()
    return n


def local_workers(scheduler: str) -> int | None:
    """Worker processes asked for by ``"local"`` (one per usable core) or ``"local:N"``;
    ``None`` for anything else (a scheduler address such as ``"localhost:8786"``). A bad N
    raises ``ValueError`` (one line)."""
    if scheduler != "local" and not scheduler.startswith("local:"):
        return None
    n = scheduler.partition(":")[2]
    if not n:
        return len(_usable_cores())
    if not (n.isdigit() and int(n) >= 1):
        raise ValueError(f"--scheduler: {scheduler!r}: allowed: local, local:N (N >= 1 worker "
                         "processes on this machine) or a Dask scheduler address tcp://HOST:PORT")
    return int(n)


def _run_batch_on_worker(x64: bool, spec: ScreenSpec, members: list, out: str | None) -> list:
    """:func:`run_batch` on a Dask worker, in the client's precision (``x64``): a worker process
    never ran ``jaxleaf``'s entry point nor the user's :func:`jaxleaf.enable_x64`, and its rows
    must equal the ones the client would compute."""
    if x64:
        from .._precision import enable_x64

        enable_x64()
    return run_batch(spec, members, out)


def _client_for(scheduler, pin: bool = True, cache_dir: str | None = None):
    """``(client, cluster)`` for ``scheduler`` (``cluster`` only when started here, to close).
    Local workers are pinned (``pin``) and use ``cache_dir`` (default: this process's JAX
    persistent cache, which the CLI switches on) for compiled programs."""
    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        return None, None
    if not isinstance(scheduler, str):
        return scheduler, None  # a Client
    n = local_workers(scheduler)
    if n is not None:
        cores = _usable_cores()
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None)
        client = Client(cluster)
        from .workers import WorkerSetup, cache_setting

        # one worker per core: more workers than cores would share cores anyway
        pinned = pin and n <= len(cores) and hasattr(os, "sched_setaffinity")
        cache = cache_dir or cache_setting()  # the CLI's cache, if on
        if pinned or cache:
            client.register_plugin(WorkerSetup(cores if pinned else None, cache or None))
        return client, cluster
    return Client(scheduler), None


def screen(spec, out=None, scheduler=None, progress: bool = True, stream=None,
           plot: bool = True, pin: bool = True) -> ScreenResult:
    """Run a screen (a :class:`ScreenSpec` or a screen file path).

    Args:
        out: output directory (resumable; see the module docstring) or ``None`` (nothing written,
            no resume).
        scheduler: ``None`` (batches one after another here), a Dask ``Client``, a scheduler
            address ``"tcp://host:8786"``, or ``"local:N"`` (a LocalCluster of N processes on
            127.0.0.1). Dask workers need jaxleaf (and user metric modules) importable and, for
            snapshots, the output directory on a shared file system; rows come back to this
            process, which stores them.
        pin: with ``"local:N"`` and N at most the cores this process may use, pin worker ``k``
            to the ``k``-th of them (:func:`jaxleaf.screening.workers.pin_process`; measured
            faster on a CPU).
    """
    if not isinstance(spec, ScreenSpec):
        spec = load_screen(spec)
    members = spec.members()
    store = None
    done: dict = {}
    if out is not None:
        out = Path(out)
        store = ResultStore(out, spec)
        store.prepare()
        done = store.done(members)
    todo = [m for m in members if m.index not in done]
    bar = MemberProgress(len(members), skipped=len(done), stream=stream, enabled=progress)
    rows = dict(done)

    def on_row(row):
        rows[row["member"]] = row
        if store is not None:
            store.add(row)
        bar.update(row)

    batches = spec.batches(todo)
    if progress and batches:  # the first rows come only after a batch compiled and ran
        (stream or sys.stderr).write(
            f"jaxleaf screen: {len(todo)} to run ({len(done)} done already) in {len(batches)} "
            f"batch(es) of up to {spec.batch_size}; a row is written as each member finishes "
            "(the first batch compiles first)\n")
        (stream or sys.stderr).flush()
    client, cluster = _client_for(scheduler, pin) if batches else (None, None)  # all done
    if cluster is not None and progress and 0 < len(batches) < len(cluster.workers):
        nw = len(cluster.workers)
        (stream or sys.stderr).write(
            f"jaxleaf screen: {len(batches)} batch(es) for {nw} workers, so some workers idle: "
            f"a batch_size of at most {-(-len(todo) // nw)} uses them all\n")
    try:
        if client is None:
            for b in batches:
                run_batch(spec, b, None if out is None else str(out), on_row)
        else:
            from dask.distributed import as_completed

            from .._precision import x64_enabled

            futs = [client.submit(_run_batch_on_worker, x64_enabled(), spec, b,
                                  None if out is None else str(out), pure=False)
                    for b in batches]
            for fut in as_completed(futs):
                for row in fut.result():
                    on_row(row)
    finally:
        bar.close()
        if cluster is not None:
            client.close()
            cluster.close()
    ordered = [rows[m.index] for m in members]
    warn = stopped_warning(ordered)
    if warn and progress:
        (stream or sys.stderr).write(f"jaxleaf screen: warning: {warn}\n")
    table, pl = [], None
    if out is not None:
        table_rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in ordered]
        table = write_table(table_rows, out)
        if plot:
            pl = plot_results(ordered, spec, out / "plot.png")
    return ScreenResult(rows=ordered, out=out, table=table, plot=pl, ran=len(todo),
                        skipped=len(done), spec=spec)


__all__ = ["ScreenError", "ScreenSpec", "ScreenResult", "load_screen", "screen", "run_batch",
           "local_workers",
           "tissue_metrics", "plot_results", "BUILTIN_METRICS"]
