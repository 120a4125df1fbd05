"""Fitted parameters: names, bounds and the transformed space they are optimised in.

Parameters are optimised in a transformed space: positive rates as ``log``, bounded ones through a
sigmoid (``lo + (hi - lo) * sigmoid(u)``, or in log space for ``scale = "log"`` bounds), free ones
as they are (:class:`ParamSpec`). :func:`get_values` and :func:`set_values` read and replace them
in a model (traceable).
"""

from __future__ import annotations

import dataclasses
import math
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..models._base import AbstractModel, switch_fields
from .errors import FitError

_NAME = re.compile(r"^([A-Za-z_]\w*)(?:\[(\d+)\])?$")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One fitted parameter: ``name`` as given, model ``field`` (+ ``index`` into an array field),
    the transform ``"log"`` (positive), ``"sigmoid"`` / ``"log_sigmoid"`` (bounded in ``lo, hi``)
    or ``"none"`` (free)."""

    name: str
    field: str
    index: int | None
    transform: str
    lo: float = -math.inf
    hi: float = math.inf

    def to_theta(self, u):
        """Transformed (unconstrained) value ``u`` -> parameter value."""
        if self.transform == "log":
            return jnp.exp(u)
        if self.transform == "sigmoid":
            return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(u)
        if self.transform == "log_sigmoid":
            a, b = math.log(self.lo), math.log(self.hi)
            return jnp.exp(a + (b - a) * jax.nn.sigmoid(u))
        return u

    def to_u(self, theta: float) -> float:
        """Parameter value -> transformed value (host, for starting points)."""
        theta = float(theta)
        if self.transform == "log":
            return math.log(theta)
        if self.transform in ("sigmoid", "log_sigmoid"):
            if self.transform == "sigmoid":
                f = (theta - self.lo) / (self.hi - self.lo)
            else:
                f = (math.log(theta) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
            f = min(max(f, 1e-9), 1 - 1e-9)
            return math.log(f / (1 - f))
        return theta

    def check(self, theta: float, what: str = "start") -> None:
        theta = float(theta)
        if not math.isfinite(theta):
            raise FitError(f"{what} value of {self.name!r} is not finite", f"fit.{what}")
        if self.transform == "log" and theta <= 0:
            raise FitError(f"{what} value {theta:g} of {self.name!r} must be > 0 (fitted as a "
                           "positive rate in log space; give bounds or 'free' otherwise)",
                           f"fit.{what}")
        if self.transform in ("sigmoid", "log_sigmoid") and not self.lo < theta < self.hi:
            raise FitError(f"{what} value {theta:g} of {self.name!r} must lie strictly inside "
                           f"its bounds [{self.lo:g}, {self.hi:g}]", f"fit.{what}")


def _model_fields(model: AbstractModel) -> dict:
    return {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}


def param_specs(model: AbstractModel, params, bounds: dict | None = None) -> tuple:
    """Parse parameter names (VirtualLeaf names or field names, ``"D[0]"`` for one entry of an
    array parameter) and bounds (``"positive"`` (default), ``"free"``, ``[lo, hi]`` or
    ``{"lo": .., "hi": .., "scale": "log"|"linear"}``) into :class:`ParamSpec` s."""
    bounds = dict(bounds or {})
    if isinstance(params, str):
        params = [params]
    params = list(params)
    if not params:
        raise FitError("no parameters to fit: name at least one", "fit.params")
    fields = _model_fields(model)
    aliases = dict(getattr(model, "param_aliases", {}))
    allowed = sorted(set(type(model).param_names()))
    specs, seen = [], set()
    for name in params:
        if not isinstance(name, str):
            raise FitError(f"parameter names must be strings, got {name!r}", "fit.params")
        m = _NAME.match(name.strip())
        if not m:
            raise FitError(f"bad parameter name {name!r} (use e.g. 'aux_breakdown' or 'D[0]')",
                           "fit.params")
        base, idx = m.group(1), m.group(2)
        field = aliases.get(base, base)
        if field not in fields:
            raise FitError(f"unknown parameter {name!r} for model {model.name!r}; allowed: "
                           f"{', '.join(allowed)}", "fit.params")
        if field in switch_fields(type(model)):
            raise FitError(f"parameter {name!r} of model {model.name!r} is a switch (a static "
                           "field that picks a rule), not a differentiable parameter",
                           "fit.params")
        val = np.asarray(fields[field])
        if idx is None:
            if val.size != 1:
                raise FitError(f"parameter {name!r} has {val.size} entries; fit one of them, "
                               f"e.g. '{base}[0]'", "fit.params")
            index = 0 if val.ndim == 1 else None
        else:
            index = int(idx)
            if val.ndim != 1 or index >= val.shape[0]:
                raise FitError(f"parameter {name!r}: index {index} out of range (shape "
                               f"{val.shape})", "fit.params")
        key = (field, index)
        if key in seen:
            raise FitError(f"parameter {name!r} is named twice", "fit.params")
        seen.add(key)
        if name in bounds:
            b = bounds.pop(name)
        elif base in bounds:
            b = bounds.pop(base)
        else:
            b = "positive"
        specs.append(_bound_spec(name, field, index, b))
    if bounds:
        k = next(iter(bounds))
        raise FitError(f"bounds given for {k!r}, which is not fitted (fitted: "
                       f"{', '.join(params)})", "fit.bounds")
    return tuple(specs)


def _bound_spec(name, field, index, b) -> ParamSpec:
    key = "fit.bounds"
    if isinstance(b, str):
        if b == "positive":
            return ParamSpec(name, field, index, "log")
        if b == "free":
            return ParamSpec(name, field, index, "none")
        raise FitError(f"bounds of {name!r}: {b!r} is not 'positive', 'free', [lo, hi] or "
                       "{lo, hi, scale}", key)
    scale = "linear"
    if isinstance(b, dict):
        extra = set(b) - {"lo", "hi", "scale"}
        if extra or "lo" not in b or "hi" not in b:
            raise FitError(f"bounds of {name!r}: give lo, hi (and optionally scale)", key)
        lo, hi, scale = b["lo"], b["hi"], b.get("scale", "linear")
    elif isinstance(b, (list, tuple)) and len(b) == 2:
        lo, hi = b
    else:
        raise FitError(f"bounds of {name!r}: expected 'positive', 'free', [lo, hi] or "
                       f"{{lo, hi, scale}}, got {b!r}", key)
    try:
        lo, hi = float(lo), float(hi)
    except (TypeError, ValueError):
        raise FitError(f"bounds of {name!r}: lo and hi must be numbers", key) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise FitError(f"bounds of {name!r}: need finite lo < hi, got [{lo:g}, {hi:g}]", key)
    if scale not in ("linear", "log"):
        raise FitError(f"bounds of {name!r}: scale must be 'linear' or 'log'", key)
    if scale == "log" and lo <= 0:
        raise FitError(f"bounds of {name!r}: scale = 'log' needs lo > 0", key)
    return ParamSpec(name, field, index, "log_sigmoid" if scale == "log" else "sigmoid", lo, hi)


def get_values(model: AbstractModel, specs) -> np.ndarray:
    """Current values of the fitted parameters of ``model``, ``(P,)``."""
    out = []
    for s in specs:
        v = np.asarray(getattr(model, s.field), float)
        out.append(float(v[s.index] if s.index is not None else v))
    return np.asarray(out)


def set_values(model: AbstractModel, specs, theta) -> AbstractModel:
    """``model`` with the fitted parameters replaced by ``theta (P,)`` (traceable)."""
    for i, s in enumerate(specs):
        leaf = getattr(model, s.field)
        v = jnp.asarray(theta[i], leaf.dtype)
        new = leaf.at[s.index].set(v) if s.index is not None else jnp.reshape(v, leaf.shape)
        model = eqx.tree_at(lambda m, f=s.field: getattr(m, f), model, new)
    return model


def _theta(specs, u):
    return jnp.stack([s.to_theta(u[i]) for i, s in enumerate(specs)])


def _starts(specs, start_values):
    theta = np.asarray(start_values, float).reshape(-1)
    if theta.shape[0] != len(specs):
        raise FitError(f"{theta.shape[0]} start values for {len(specs)} parameters", "fit.start")
    for s, v in zip(specs, theta):
        s.check(v)
    return np.asarray([s.to_u(v) for s, v in zip(specs, theta)])
