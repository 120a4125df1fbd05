"""Scene files: a TOML description of a run (initial tissue, effects, parameters, run length).

A scene is read with :func:`load_scene`, validated completely (every key, type and range, the
contradictions between sections) and its tissue is built *before* anything is written, so a bad
scene never leaves a half-written output directory. Every problem raises :class:`SceneError`,
whose message is one line ``<file>: <section.key>: <what is wrong and what is allowed>``.

Layout (VirtualLeaf parameter names and defaults where they exist)::

    description = "free text"            # optional

    [tissue]                             # exactly one source; default start = "one_cell"
    start = "one_cell"                   # "one_cell" (n, radius)
                                         # | "grid" (nx, ny, size, sub) | "hex" (nx, ny, radius)
                                         # | "rectangle" (width, height, nx, ny)
    # snapshot = "frames/000100.npz"     # or a jaxleaf snapshot (path relative to the scene file)
    # leafml = "leaf.xml"                # or a VirtualLeaf LeafML file

    [effects]                            # what is simulated; an effect not listed is not compiled
    enabled = ["area", "wall_springs", "growth", "division", "yielding"]
                                         # also "cell_length", "chemistry", and
                                         # "wall_elements" in place of "wall_springs"

    [mechanics]                          # energy terms and Metropolis relaxation
    lambda_area = 1.0                    # lambda_A (VirtualLeaf fixes it to 1)
    lambda_length = 100.0                # lambda_M, wall springs
    edge_rest_length = 3.09017           # L_T
    rel_perimeter_stiffness = 2.0        # w_e of margin elements (Fig. 2A: 2, Fig. 2B: 1)
    elastic_modulus = 50.0               # effect "wall_elements" (VirtualLeaf2021)
    elastic_limit = 1.15                 # effect "wall_elements": plastic above limit * base
    T = 1.0
    mc_stepsize = 0.4
    energy_threshold = 1000.0
    criterion = "virtualleaf"            # "virtualleaf" | "per_node" | "fixed"
    proposal = "square"                  # "square" (VirtualLeaf) | "disk" (the paper)
    max_sweeps = 1000
    min_sweeps = 1
    check_simple = true

    [growth]                             # effects "growth" and "division" (ConstantGrowth)
    cell_expansion_rate = 5.0            # A_T += rate per step
    rel_cell_div_threshold = 2.0         # divide when a > threshold * base_area

    [topology]                           # effects "division" and "yielding"
    yielding_threshold = 4.0             # split elements longer than threshold * L_T
    collapse_node_threshold = 0.05

    [cell_length]                        # effect "cell_length": both keys required
    target_length = 60.0                 # E, set on every cell of the initial tissue
    lambda_celllength = 50.0             # lambda_E

    [chemistry]                          # effect "chemistry" -> jaxleaf.chemistry.solver.Chemistry
    model = "tutorial2"                  # a name in jaxleaf.models.MODELS (required)
    rd_dt = 1.0                          # optional; rtol, atol, solver, max_steps, convention too
    [model]                              # free-form model parameters -> Model.from_params(dict)

    [run]
    steps = 100
    max_cells = 0                        # stop once the tissue has this many cells (0: no limit)
    save_every = 10                      # a snapshot + picture every N steps (and the last one)
    seed = 0
    dtype = "float64"                    # or "float32"

    [output]                             # pictures and movie
    color_by = "area"                    # a cell field, a chemical, "cell_type", "none", ...
    walls_by = ""                        # a wall chemical (transporter), e.g. "PIN"; "" = none
    pictures = true
    movie = true
    fps = 10
    dpi = 100
    scale = "linear"                     # or "log" (colour scale of the cells)
    color_range = "run"                  # one scale for every frame, or "frame": each its own
    vmin = 0.0                           # ends of the colour scale (default: the values')
    vmax = 1.0
    vmax_quantile = 1.0                  # cap the scale at this quantile of the values
    cmap = "viridis"                     # a matplotlib colour map
    overlay = ""                         # "source_polar_file": Fig. 4's channel as a line

Settings of an effect that is not enabled would do nothing, so they are an error: a section of
the file for such an effect (``[chemistry]``/``[model]``: "chemistry"; ``[cell_length]``;
``[growth]``: "growth" or "division"; ``[topology]``: "division" or "yielding"; ``[mechanics]``:
"area", "wall_springs" or "cell_length"), and any override (``--set``) of a key in one. The one
exception: when ``effects.enabled`` itself is overridden, the file's sections of the effects it
switches off are validated but unused (an effect is switched off with ``--set
effects.enabled=[...]`` without editing its section away).

``--set`` values are blamed on ``--set section.key`` in error messages, and a file path given with
``--set`` (``tissue.snapshot``, ``tissue.leafml``) is relative to the working directory; paths in
the file (and keyword overrides of :func:`load_scene`) are relative to the file's folder.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..tissue.tissue import Tissue

# ----------------------------------------------------------------------------- errors


class SceneError(ValueError):
    """A scene is invalid. ``str(err)`` is one line: ``<file>: <key>: <message>``."""

    def __init__(self, file, key: str | None, message: str):
        self.file = str(file)
        self.key = key
        self.message = message
        super().__init__(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")


def _suggest(name: str, allowed) -> str:
    allowed = sorted(allowed)
    close = difflib.get_close_matches(str(name), allowed, n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"{hint}allowed: {', '.join(allowed)}"


# ----------------------------------------------------------------------------- schema

EFFECTS = ("area", "wall_springs", "wall_elements", "cell_length", "growth", "division",
           "yielding", "chemistry")
ENERGY_EFFECTS = ("area", "wall_springs", "wall_elements", "cell_length")
DEFAULT_EFFECTS = ["area", "wall_springs", "growth", "division", "yielding"]

START_PARAMS = {
    "one_cell": {"n": 10, "radius": 10.0},
    "grid": {"nx": 3, "ny": 3, "size": 10.0, "sub": 1},
    "hex": {"nx": 4, "ny": 4, "radius": 10.0},
    "rectangle": {"width": 20.0, "height": 10.0, "nx": 6, "ny": 3},
}
_START_CHECKS = {
    "n": ("int", 3, None), "radius": ("float", 0.0, None), "nx": ("int", 1, None),
    "ny": ("int", 1, None), "size": ("float", 0.0, None), "sub": ("int", 1, None),
    "width": ("float", 0.0, None), "height": ("float", 0.0, None),
}


@dataclasses.dataclass(frozen=True)
class Key:
    """One scene key: type ("float", "int", "bool", "str", "list[str]"), default (``None``:
    optional, no default; ``REQUIRED``: must be given where its effect is on), range, choices."""

    kind: str
    default: Any = None
    lo: float | None = None  # minimum (inclusive unless lo_open)
    hi: float | None = None  # maximum (exclusive)
    lo_open: bool = False
    choices: tuple | None = None
    doc: str = ""


REQUIRED = object()

#: Sections that only matter when one of these effects is enabled.
EFFECT_SECTIONS = {
    "chemistry": ("chemistry",), "model": ("chemistry",), "cell_length": ("cell_length",),
    "growth": ("growth", "division"), "topology": ("division", "yielding"),
    "mechanics": ENERGY_EFFECTS,
}
#: Scene keys that are file paths.
PATH_KEYS = ("tissue.snapshot", "tissue.leafml")
#: Sections that mark another kind of file, and the command that reads it.
OTHER_FILES = {"screen": ("screen", "screen"), "parameters": ("screen", "screen"),
               "fit": ("fit", "fit"), "data": ("fit", "fit"), "synthetic": ("fit", "fit")}

SCHEMA: dict[str, dict[str, Key]] = {
    "effects": {
        "enabled": Key("list[str]", DEFAULT_EFFECTS, choices=EFFECTS,
                       doc="effects to simulate"),
    },
    "mechanics": {
        "lambda_area": Key("float", 1.0, lo=0.0),
        "lambda_length": Key("float", 100.0, lo=0.0),
        "edge_rest_length": Key("float", 3.09017, lo=0.0, lo_open=True),
        "rel_perimeter_stiffness": Key("float", 2.0, lo=0.0),
        "elastic_modulus": Key("float", 50.0, lo=0.0),
        "elastic_limit": Key("float", 1.15, lo=0.0, lo_open=True),
        "T": Key("float", 1.0, lo=0.0),
        "mc_stepsize": Key("float", 0.4, lo=0.0, lo_open=True),
        "energy_threshold": Key("float", 1000.0, lo=0.0),
        "criterion": Key("str", "virtualleaf", choices=("virtualleaf", "per_node", "fixed")),
        "proposal": Key("str", "square", choices=("square", "disk")),
        "max_sweeps": Key("int", 1000, lo=1),
        "min_sweeps": Key("int", 1, lo=0),
        "check_simple": Key("bool", True),
    },
    "growth": {
        "rule": Key("str", "auto", choices=("auto", "constant", "model")),
        "cell_expansion_rate": Key("float", 5.0, lo=0.0),
        "rel_cell_div_threshold": Key("float", 2.0, lo=0.0, lo_open=True),
    },
    "topology": {
        "yielding_threshold": Key("float", 4.0, lo=0.0, lo_open=True),
        "collapse_node_threshold": Key("float", 0.05, lo=0.0, hi=0.5),
    },
    "cell_length": {
        "target_length": Key("float", REQUIRED, lo=0.0, lo_open=True),
        "lambda_celllength": Key("float", REQUIRED, lo=0.0, lo_open=True),
    },
    "chemistry": {
        "model": Key("str", REQUIRED),
        "rd_dt": Key("float", None, lo=0.0, lo_open=True),
        "ode_accuracy": Key("float", None, lo=0.0, lo_open=True),
        "dt": Key("float", None, lo=0.0, lo_open=True),
        "rtol": Key("float", None, lo=0.0, lo_open=True),
        "atol": Key("float", None, lo=0.0, lo_open=True),
        "solver": Key("str", None),
        "max_steps": Key("int", None, lo=1),
        "convention": Key("str", None, choices=("physical", "virtualleaf")),
        "dilution": Key("bool", None),
        "initial_conditions": Key("bool", None),
    },
    "run": {
        "steps": Key("int", 100, lo=0),
        "max_cells": Key("int", 0, lo=0),
        "save_every": Key("int", 10, lo=1),
        "seed": Key("int", 0),
        "dtype": Key("str", "float64", choices=("float64", "float32")),
    },
    "output": {
        "color_by": Key("str", "area"),
        "walls_by": Key("str", ""),
        "pictures": Key("bool", True),
        "movie": Key("bool", True),
        "fps": Key("int", 10, lo=1),
        "dpi": Key("int", 100, lo=10, hi=1000),
        "vmin": Key("float", None),
        "vmax": Key("float", None),
        "vmax_quantile": Key("float", 1.0, lo=0.0, lo_open=True),
        "scale": Key("str", "linear", choices=("linear", "log")),
        "cmap": Key("str", "viridis"),
        "color_range": Key("str", "run", choices=("run", "frame")),
        "overlay": Key("str", "", choices=("", "source_polar_file")),
    },
}
#: Sections whose keys are free-form (checked by their consumer): the model's parameters.
FREE_SECTIONS = ("model",)
TISSUE_SOURCES = ("start", "snapshot", "leafml")
TOP_LEVEL_KEYS = ("description",)


# ----------------------------------------------------------------------------- values


def _kind_name(v) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a float"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def check_value(file, key: str, spec: Key, v):
    """Check (and normalise) one value against its :class:`Key`; raise :class:`SceneError`."""

    def bad(msg):
        return SceneError(file, key, msg)

    kind = spec.kind
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise bad(f"expected a number, got {_kind_name(v)} ({v!r})")
        v = float(v)
        if not math.isfinite(v):
            raise bad(f"must be finite, got {v}")
    elif kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad(f"expected an integer, got {_kind_name(v)} ({v!r})")
    elif kind == "bool":
        if not isinstance(v, bool):
            raise bad(f"expected true or false, got {_kind_name(v)} ({v!r})")
    elif kind == "str":
        if not isinstance(v, str):
            raise bad(f"expected a string, got {_kind_name(v)} ({v!r})")
    elif kind == "list[str]":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise bad(f"expected a list of strings, got {_kind_name(v)} ({v!r})")
        if spec.choices:
            for x in v:
                if x not in spec.choices:
                    raise bad(f"unknown effect {x!r}; {_suggest(x, spec.choices)}")
        v = list(dict.fromkeys(v))  # drop repeats, keep order
    if kind in ("float", "int"):
        if spec.lo is not None and (v <= spec.lo if spec.lo_open else v < spec.lo):
            rel = ">" if spec.lo_open else ">="
            rng = f"must be {rel} {spec.lo:g}"
            if spec.hi is not None:
                rng += f" and < {spec.hi:g}"
            raise bad(f"{rng}, got {v:g}")
        if spec.hi is not None and v >= spec.hi:
            lo = "" if spec.lo is None else f"{'>' if spec.lo_open else '>='} {spec.lo:g} and "
            raise bad(f"must be {lo}< {spec.hi:g}, got {v:g}")
    if kind == "str" and spec.choices and v not in spec.choices:
        raise bad(f"{v!r} is not allowed; {_suggest(v, spec.choices)}")
    return v


def parse_value(text: str):
    """Parse a ``--set`` value as a TOML value (``10``, ``1e-3``, ``true``, ``["a", "b"]``,
    ``"x"``), falling back to the raw string (so ``--set chemistry.model=meinhardt`` works)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(item: str) -> tuple[str, Any]:
    """``"section.key=value"`` -> ``("section.key", value)``; raises ValueError if malformed."""
    if "=" not in item:
        raise ValueError(f"--set {item!r}: expected section.key=value")
    k, v = item.split("=", 1)
    k = k.strip()
    if "." not in k or not all(k.split(".")):
        raise ValueError(f"--set {item!r}: the key must be section.key (e.g. run.steps=10)")
    return k, parse_value(v.strip())


def apply_overrides(raw: dict, overrides: dict, file) -> dict:
    """Return a copy of the raw scene dict with ``{"section.key": value}`` overrides applied."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if len(parts) == 1:
            if parts[0] in TOP_LEVEL_KEYS:
                out[parts[0]] = value
                continue
            if isinstance(value, dict):
                out.setdefault(parts[0], {})
                if not isinstance(out[parts[0]], dict):
                    raise SceneError(file, parts[0], "is not a table")
                out[parts[0]].update(value)
                continue
            raise SceneError(file, dotted, "an override must name section.key")
        sec = out.setdefault(parts[0], {})
        if not isinstance(sec, dict):
            raise SceneError(file, parts[0], f"expected a table, got {_kind_name(sec)}")
        if parts[0] == "tissue" and len(parts) == 2 and parts[1] in TISSUE_SOURCES:
            # Overriding the tissue source replaces the file's source (and its size parameters
            # when switching to a file), instead of contradicting it.
            for k in list(sec):
                if k in TISSUE_SOURCES or parts[1] != "start":
                    del sec[k]
        node = sec
        for p in parts[1:-1]:  # nested tables (free-form model parameters)
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SceneError(file, dotted, "cannot set a key inside a non-table value")
        node[parts[-1]] = value
    return out


# ----------------------------------------------------------------------------- TOML writer


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else _toml_str(k)


def _toml_str(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, Path):
        return _toml_str(str(v))
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def dumps_toml(data: dict) -> str:
    """Write a dict of scalars, lists and (nested) tables as TOML (round-trips with tomllib)."""
    lines: list[str] = []

    def table(prefix: list, d: dict):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and scalars:  # empty tables are left out
            if lines:
                lines.append("")
            lines.append("[" + ".".join(_toml_key(p) for p in prefix) + "]")
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs.items():
            table(prefix + [k], v)

    table([], data)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the scene


@dataclasses.dataclass
class Scene:
    """A validated scene: the resolved settings (defaults filled in) and the initial tissue.

    Attributes:
        path: the scene file (or ``"<dict>"``).
        data: resolved settings, ``data[section][key]``; free-form ``data["model"]``.
        tissue: the initial :class:`Tissue` (a fresh copy is simulated by :meth:`simulation`).
        effects: the enabled effects (tuple, in :data:`EFFECTS` order).
    """

    path: str
    data: dict
    tissue: Tissue
    effects: tuple

    # -- convenience accessors
    def __getitem__(self, section: str) -> dict:
        return self.data[section]

    @property
    def steps(self) -> int:
        return self.data["run"]["steps"]

    @property
    def max_cells(self) -> int | None:
        return self.data["run"]["max_cells"] or None

    @property
    def seed(self) -> int:
        return self.data["run"]["seed"]

    def enabled(self, effect: str) -> bool:
        return effect in self.effects

    def to_toml(self) -> str:
        """The resolved scene as TOML (every default written out; re-loadable)."""
        return dumps_toml(self.data)

    # -- building the engine objects (only what the effects need)
    def mech_params(self):
        from ..mechanics.energy import MechParams

        m = self.data["mechanics"]
        return MechParams(
            lambda_area=m["lambda_area"], lambda_length=m["lambda_length"],
            edge_rest_length=m["edge_rest_length"],
            rel_perimeter_stiffness=m["rel_perimeter_stiffness"], T=m["T"],
            mc_stepsize=m["mc_stepsize"], energy_threshold=m["energy_threshold"],
            elastic_modulus=m["elastic_modulus"], elastic_limit=m["elastic_limit"],
        )

    def mechanics_options(self):
        """:class:`MechanicsOptions` with the enabled energy terms, or ``None`` (no relaxation)."""
        from ..mechanics.simulate import MechanicsOptions

        terms = tuple(e for e in ENERGY_EFFECTS if e in self.effects)
        if not terms:
            return None
        m = self.data["mechanics"]
        return MechanicsOptions(terms=terms, criterion=m["criterion"], proposal=m["proposal"],
                                max_sweeps=m["max_sweeps"], min_sweeps=m["min_sweeps"],
                                check_simple=m["check_simple"])

    def topology_options(self):
        from ..mechanics.simulate import TopologyOptions

        div, yld = self.enabled("division"), self.enabled("yielding")
        if not (div or yld):
            return None
        tp = self.data["topology"]
        return TopologyOptions(division=div, yielding=yld,
                               yielding_threshold=tp["yielding_threshold"],
                               collapse_node_threshold=tp["collapse_node_threshold"])

    def growth_rule(self) -> str | None:
        """``"constant"``, ``"model"`` or ``None`` (neither growth nor division enabled).

        ``growth.rule = "auto"`` picks the chemistry model's housekeeping when the ``chemistry``
        effect is on (the model decides growth and division, e.g. morphogen thresholds), and
        :class:`ConstantGrowth` otherwise.
        """
        if not (self.enabled("growth") or self.enabled("division")):
            return None
        rule = self.data["growth"]["rule"]
        if rule == "auto":
            rule = "model" if self.enabled("chemistry") else "constant"
        return rule

    def housekeeping(self, chemistry=None):
        """The growth/division rule, or ``None`` when neither effect is on.

        ``constant``: :class:`ConstantGrowth` with ``growth``/``division`` switched as enabled;
        ``model``: the chemistry model's own rule (``chemistry.housekeeping``); then disabling
        "division" still stops divisions (the topology step skips them).
        """
        rule = self.growth_rule()
        if rule is None:
            return None
        if rule == "model":
            chemistry = chemistry if chemistry is not None else self.chemistry()
            return chemistry.housekeeping
        from ..mechanics.growth import ConstantGrowth

        g = self.data["growth"]
        return ConstantGrowth(cell_expansion_rate=g["cell_expansion_rate"],
                              rel_cell_div_threshold=g["rel_cell_div_threshold"],
                              growth=self.enabled("growth"), division=self.enabled("division"))

    def chemistry(self, tissue: Tissue | None = None):
        """A fresh :class:`jaxleaf.chemistry.solver.Chemistry` of the scene's model, or ``None``.

        Imported only here, only when the ``chemistry`` effect is enabled: a mechanics-only scene
        never imports or builds an ODE solve. ``tissue`` (already carrying the model's initial
        conditions, see :attr:`tissue`) is bound to it.
        """
        if not self.enabled("chemistry"):
            return None
        chem = _build_chemistry(self.path, self.data)
        if tissue is not None:
            chem.bind(tissue)
        return chem

    def initial_tissue(self) -> Tissue:
        """A fresh copy of the initial tissue (scene settings and initial conditions applied)."""
        t = self.tissue.copy()
        t.touch(edges=True)
        return t

    def simulation(self, tissue: Tissue | None = None):
        """Build the :class:`jaxleaf.mechanics.simulate.Simulation` (only the enabled effects)."""
        import jax.numpy as jnp

        from ..mechanics.simulate import Simulation
        from ..precision import require_x64

        dtype = jnp.float32 if self.data["run"]["dtype"] == "float32" else jnp.float64
        # before the model's parameter arrays are made (they would be float32)
        require_x64(f"{self.path or 'the scene'} (run.dtype = \"float64\")", dtype)
        tissue = self.initial_tissue() if tissue is None else tissue
        chem = self.chemistry(tissue)
        return Simulation(
            tissue,
            params=self.mech_params(),
            mechanics=self.mechanics_options(),
            topology=self.topology_options(),
            housekeeping=self.housekeeping(chem),
            chemistry=chem,
            seed=self.seed,
            dtype=dtype,
        )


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


# ----------------------------------------------------------------------------- loading


def _flatten_overrides(overrides: dict) -> dict:
    """Accept ``{"run.steps": 5}``, ``{"run__steps": 5}`` and ``{"run": {"steps": 5}}``."""
    flat = {}
    for k, v in overrides.items():
        k = k.replace("__", ".")
        if "." not in k and isinstance(v, dict):
            for kk, vv in v.items():
                flat[f"{k}.{kk}"] = vv
        else:
            flat[k] = v
    return flat


def _read_toml(path: Path) -> dict:
    if not path.exists():
        raise SceneError(path, None, "no such scene file")
    if path.is_dir():
        raise SceneError(path, None, "is a directory, not a scene file")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(path, None, f"not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(path, None, f"cannot read: {e}") from None


def load_scene(path, sets: list | tuple = (), **overrides) -> Scene:
    """Read, validate and resolve a scene file, and build its initial tissue.

    Args:
        path: a TOML scene file, or a dict with the same layout (``path`` is then ``"<dict>"``).
        sets: ``"section.key=value"`` strings (the CLI's ``--set``; values parsed as TOML).
        **overrides: ``run__steps=5`` or ``run={"steps": 5}`` (or ``**{"run.steps": 5}``),
            applied after ``sets``.
    Raises:
        SceneError: one line naming the file, the key and what is allowed.
    """
    if isinstance(path, dict):
        file, raw, base = "<dict>", path, Path.cwd()
    else:
        p = Path(path)
        file, raw, base = str(p), _read_toml(p), p.resolve().parent
    flat, from_set = {}, set()
    for item in sets:
        try:
            k, v = parse_set(item)
        except ValueError as e:
            raise SceneError(file, None, str(e)) from None
        if k in PATH_KEYS and isinstance(v, str) and v:  # typed here: relative to the cwd
            q = Path(v).expanduser()
            v = str(q if q.is_absolute() else Path.cwd() / q)
        flat[k] = v
        from_set.add(k)
    kw = _flatten_overrides(overrides)
    flat.update(kw)
    from_set -= set(kw)
    try:
        file_raw = raw
        raw = apply_overrides(raw, flat, file)
        data = resolve(raw, file, base)
        _check_enabled(file, file_raw, flat, data)
        tissue = build_tissue(data, file, base)
        scene = Scene(path=file, data=data, tissue=tissue, effects=tuple(
            e for e in EFFECTS if e in data["effects"]["enabled"]))
        _check_against_tissue(scene)
    except SceneError as e:
        k = _blame_set(e, from_set, file_raw)
        if k is None:
            raise
        raise SceneError(e.file, f"--set {k}", e.message) from None
    return scene


def _blame_set(e: SceneError, from_set: set, file_raw: dict) -> str | None:
    """The ``--set`` key an error is about (its key, or the section it introduced), or None."""
    if not e.key or e.key.startswith("--set") or not from_set:
        return None
    if e.key in from_set:
        return e.key
    for k in sorted(from_set):
        sec = k.split(".")[0]
        if e.key == sec and sec not in file_raw:
            return k
    return None


def _check_enabled(file, file_raw: dict, flat: dict, data: dict) -> None:
    """Settings of an effect that is not enabled are an error (see the module docstring)."""
    enabled = data["effects"]["enabled"]

    def off(sec):
        need = EFFECT_SECTIONS.get(sec)
        return need is not None and not any(e in enabled for e in need)

    def hint(sec):
        need = EFFECT_SECTIONS[sec]
        names = " or ".join(repr(e) for e in need)
        return (f"effect {names} is not enabled (effects.enabled = {enabled}), so this would do "
                f"nothing; add {'one' if len(need) > 1 else 'it'} to effects.enabled")

    for k in flat:
        sec = k.split(".")[0]
        if off(sec):
            raise SceneError(file, k, hint(sec))
    if "effects.enabled" in flat:  # switching an effect off leaves its section unused
        return
    for sec in file_raw:
        if off(sec) and isinstance(file_raw[sec], dict) and file_raw[sec]:
            raise SceneError(file, sec, f"[{sec}] is given but {hint(sec)}, or remove [{sec}]")


def resolve(raw: dict, file, base: Path) -> dict:
    """Validate every section and key of a raw scene dict; return it with defaults filled in."""
    allowed_sections = set(SCHEMA) | set(FREE_SECTIONS) | {"tissue"}
    other = next((k for k in raw if k in OTHER_FILES), None)
    if other is not None:
        kind, cmd = OTHER_FILES[other]
        raise SceneError(file, None, f"this is a {kind} file, not a scene (it has a [{other}] "
                         f"section); run it with: jaxleaf {cmd} {file}")
    for k, v in raw.items():
        if k in TOP_LEVEL_KEYS:
            if not isinstance(v, str):
                raise SceneError(file, k, f"expected a string, got {_kind_name(v)}")
            continue
        if k not in allowed_sections:
            raise SceneError(file, k, f"unknown section; {_suggest(k, allowed_sections)}")
        if not isinstance(v, dict):
            raise SceneError(file, k, f"expected a table [{k}], got {_kind_name(v)}")
    data: dict = {k: raw[k] for k in TOP_LEVEL_KEYS if k in raw}
    data["tissue"] = _resolve_tissue(raw.get("tissue", {}), file, base)
    effects = check_value(file, "effects.enabled", SCHEMA["effects"]["enabled"],
                          raw.get("effects", {}).get("enabled", DEFAULT_EFFECTS))
    enabled = set(effects)
    for sec, keys in SCHEMA.items():
        given = raw.get(sec, {})
        for k in given:
            if k not in keys:
                raise SceneError(file, f"{sec}.{k}", f"unknown key; {_suggest(k, keys)}")
        out = {}
        for k, spec in keys.items():
            if k in given:
                out[k] = check_value(file, f"{sec}.{k}", spec, given[k])
            elif spec.default is REQUIRED:
                if sec in enabled:  # cell_length / chemistry need these when switched on
                    raise SceneError(file, f"{sec}.{k}",
                                     f"required when effect {sec!r} is enabled ({spec.kind})")
            elif spec.default is not None:
                out[k] = list(spec.default) if isinstance(spec.default, list) else spec.default
        data[sec] = out
    data["effects"]["enabled"] = effects
    data["model"] = dict(raw.get("model", {}))
    # Contradictions between keys.
    m = data["mechanics"]
    if "wall_springs" in effects and "wall_elements" in effects:
        raise SceneError(file, "effects.enabled",
                         "\"wall_springs\" and \"wall_elements\" together count the wall springs "
                         "twice; \"wall_elements\" holds the classic springs of elements without "
                         "a stiffness: enable one of them")
    if m["min_sweeps"] > m["max_sweeps"]:
        raise SceneError(file, "mechanics.min_sweeps",
                         f"({m['min_sweeps']}) must not exceed mechanics.max_sweeps "
                         f"({m['max_sweeps']})")
    if data["model"] and "chemistry" not in enabled and "chemistry" not in raw:
        raise SceneError(file, "model", "model parameters given without a [chemistry] section; "
                         "add [chemistry] model = \"...\" and enable effect \"chemistry\"")
    return data


def _resolve_tissue(t: dict, file, base: Path) -> dict:
    for k in t:
        if k not in TISSUE_SOURCES and not any(k in p for p in START_PARAMS.values()):
            allowed = set(TISSUE_SOURCES).union(*START_PARAMS.values())
            raise SceneError(file, f"tissue.{k}", f"unknown key; {_suggest(k, allowed)}")
    sources = [k for k in TISSUE_SOURCES if k in t]
    if len(sources) > 1:
        raise SceneError(file, f"tissue.{sources[1]}",
                         f"conflicts with tissue.{sources[0]}: give exactly one of "
                         + ", ".join(TISSUE_SOURCES))
    src = sources[0] if sources else "start"
    if src == "start":
        start = t.get("start", "one_cell")
        if not isinstance(start, str):
            raise SceneError(file, "tissue.start", f"expected a string, got {_kind_name(start)}")
        if start not in START_PARAMS:
            raise SceneError(file, "tissue.start",
                             f"unknown start {start!r}; {_suggest(start, START_PARAMS)} "
                             "(or tissue.snapshot / tissue.leafml)")
        params = START_PARAMS[start]
        out = {"start": start}
        for k in t:
            if k == "start":
                continue
            if k not in params:
                raise SceneError(file, f"tissue.{k}",
                                 f"not a parameter of start = {start!r}; allowed: "
                                 + ", ".join(params))
        for k, default in params.items():
            kind, lo, _ = _START_CHECKS[k]
            spec = Key(kind, default, lo=lo, lo_open=(kind == "float"))
            out[k] = check_value(file, f"tissue.{k}", spec, t.get(k, default))
        return out
    v = t[src]
    if not isinstance(v, str) or not v:
        raise SceneError(file, f"tissue.{src}", f"expected a file path string, got {v!r}")
    extra = [k for k in t if k != src]
    if extra:
        raise SceneError(file, f"tissue.{extra[0]}",
                         f"size parameters apply to tissue.start only, not tissue.{src}")
    p = Path(v).expanduser()
    p = p if p.is_absolute() else (base / p)
    if not p.is_file():
        raise SceneError(file, f"tissue.{src}", f"no such file: {p}")
    return {src: str(p.resolve())}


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
