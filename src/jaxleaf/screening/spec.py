"""Parameter screens: one base scene run over a grid / random / Latin-hypercube sample of scene
parameters and seeds; a tidy table of final-tissue metrics per member, a plot, resumable.

Screen file (TOML; paths relative to the screen file)::

    [screen]
    scene = "../configs/fig2a_stiff_margin.toml"   # the base scene (required)
    method = "grid"            # "grid" (all combinations) | "random" | "lhs" (Latin hypercube)
    n = 16                     # points for random / lhs (grid: the product of the value lists)
    sample_seed = 0            # seed of the random / lhs sample
    seeds = [1, 2]             # run seeds (run.seed): a list, or an int n for 0 .. n-1
    batch_size = 32            # members per batch (one program each); not given: 32, and on
                               # Dask at most ceil(members / worker threads) (see below)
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
the compiled program split batches), ``batch_size`` at most. A screen file (or ``--batch-size``)
that gives ``batch_size`` gets exactly that, wherever it runs. Without it the batches hold at most
32 members when they run in this process, and at most ``ceil(members to run / workers)`` on Dask
(``--scheduler local:N``: N workers; a cluster: its worker threads, counted when the screen
starts), so that every worker gets a batch instead of one batch of 32 on one worker while the
others idle (:meth:`ScreenSpec.batch_size_for`). Members of a batch share its padded capacity,
but the Metropolis draws are per node id, not per padded slot
(:mod:`jaxleaf.mechanics.metropolis`, "Randomness"), so a member's row does not depend on which
members share its batch nor on ``batch_size`` (tests/mechanics/test_padding_independence.py).

What a screen writes (the output directory, resume): :mod:`jaxleaf.screening.store`.
``--set section.key=value`` on the command line (``sets`` of :func:`load_screen`) overrides a
scene key for every member after ``[set]``; it is recorded in ``DIR/screen.toml`` (as comments), so
a rerun with other ``--set`` values is refused like a different screen file.
Every problem with a screen file raises :class:`ScreenError`, one line ``FILE: KEY: message``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from pathlib import Path

import numpy as np

from ..errors import ScreenError as ScreenError
from .metrics import BUILTIN_METRICS, _user_metric

METHODS = ("grid", "random", "lhs")
#: Members per batch when the screen file does not say (``screen.batch_size``).
DEFAULT_BATCH_SIZE = 32
SCREEN_KEYS = {"scene", "method", "n", "sample_seed", "seeds", "batch_size", "mode", "snapshots"}
SECTIONS = {"screen", "set", "parameters", "metrics", "plot"}
#: Scene keys that change the compiled program or the engine objects' structure: members that
#: differ in them run in different batches.
STATIC_PREFIXES = ("effects.", "tissue.", "chemistry.", "run.dtype", "growth.rule",
                   "mechanics.criterion", "mechanics.proposal", "mechanics.max_sweeps",
                   "mechanics.min_sweeps", "mechanics.check_simple")


def _model_switch_keys() -> frozenset:
    """``model.<name>`` of every model switch (:func:`jaxleaf.models.switch`): a static field,
    part of the compiled program, so members that differ in one run in different batches."""
    from ..models import MODELS
    from ..models._base import switch_fields

    return frozenset(f"model.{k}" for m in MODELS.values() for k in switch_fields(m))


MODEL_SWITCH_KEYS = _model_switch_keys()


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
    #: ``batch_size`` was given (screen file, ``--batch-size``, ``load_screen(batch_size=...)``);
    #: ``False``: the default, which :meth:`batch_size_for` lowers to split over workers
    batch_size_given: bool = True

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
                     if any(k == p or k.startswith(p) for p in STATIC_PREFIXES)
                     or k in MODEL_SWITCH_KEYS)

    def batch_size_for(self, n_members: int, workers: int | None = None) -> int:
        """The largest batch for ``n_members`` members to run on ``workers`` parallel workers
        (``None``: batches run one after another here): ``batch_size`` when it was given,
        else ``min(batch_size, ceil(n_members / workers))``, so that each worker gets a batch
        (measured: the 32-member screen of benchmarks/README.md ran one batch of 32 on one of
        two workers)."""
        if self.batch_size_given or not workers or workers < 2 or n_members < 1:
            return self.batch_size
        return max(1, min(self.batch_size, -(-n_members // workers)))

    def batches(self, members: list, batch_size: int | None = None) -> list:
        """Consecutive members with the same static settings, ``batch_size`` (default
        ``self.batch_size``; see :meth:`batch_size_for`) at most."""
        size = self.batch_size if batch_size is None else int(batch_size)
        out, cur, key = [], [], None
        for m in members:
            k = self.static_key(m)
            if cur and (k != key or len(cur) >= size):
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
        from ..scene.scene import SCHEMA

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
    bs = _check_type(file, "screen.batch_size", scr.get("batch_size", DEFAULT_BATCH_SIZE),
                     (int,), "an integer")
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
    from ..scene.scene import PATH_KEYS, parse_set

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
                      plot=tuple(plot.items()), search_path=search, cli_sets=tuple(cli),
                      batch_size_given="batch_size" in scr)
    _validate_scenes(spec)
    return spec


def _validate_scenes(spec: ScreenSpec) -> ScreenSpec:
    """Load the base scene with the overrides, then with each parameter's extreme values, so a
    value the scene rejects is reported before anything runs."""
    from ..scene.scene import SceneError, load_scene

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


__all__ = ["BUILTIN_METRICS", "DEFAULT_BATCH_SIZE", "METHODS", "STATIC_PREFIXES", "Member",
           "Param", "ScreenError", "ScreenSpec", "load_screen"]
