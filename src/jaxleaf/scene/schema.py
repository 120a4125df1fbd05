"""The scene file's schema and value checks (the layout is documented in
:mod:`jaxleaf.scene.scene`).

:class:`SceneError` (one line: ``<file>: <section.key>: <message>``); :data:`SCHEMA`, every
section's keys as :class:`Key` (type, default, range, choices) with the effects and tissue
starts they belong to; :func:`check_value` checks one value against its key; ``--set`` parsing
(:func:`parse_set`) and overrides of a raw scene dict (:func:`apply_overrides`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from typing import Any

from ..errors import SceneError as SceneError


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
    """One scene key: type ("float", "int", "bool", "str", "list[str]", "level": an integer
    >= 0 or ``"file"``), default (``None``:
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
        "element_rule": Key("str", "per_element", choices=("per_element", "virtualleaf_corner")),
        "compatibility_level": Key(
            "level", None,
            doc="VirtualLeaf2021's compatibility_level deciding the wall-spring term: an integer "
                ">= 0 (0 classic \"wall_springs\"; with bit 1, WALL_STIFFNESS_HAMILTONIAN, "
                "\"wall_elements\") or \"file\" (the [tissue] leafml file's <par "
                "name=\"compatibility_level\">, 65535 when it has none); absent: "
                "effects.enabled decides"),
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
    elif kind == "level":  # mechanics.compatibility_level: an integer >= 0 or "file"
        if v != "file" and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            got = f"{v}" if isinstance(v, int) and not isinstance(v, bool) else (
                f"{_kind_name(v)} ({v!r})")
            raise bad("expected an integer >= 0 (VirtualLeaf's compatibility_level: 0 classic, "
                      f"65535 its default) or \"file\" (the [tissue] leafml file's), got {got}")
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

