"""Fitting model rates to measured concentrations, differentiating through the diffrax solve.

A biologist has concentrations (or reporter intensities) in the cells of a tissue at a few times
and wants the model rates that explain them. :func:`fit` minimises a loss between the model's
predicted concentrations and the data over named model parameters, differentiating through the
reaction-transport solve of :mod:`jaxleaf._chemistry`. Solvers (:mod:`jaxleaf._fit_solve`):
Levenberg-Marquardt on forward-mode Jacobians (the default for least-squares losses with few
parameters), BFGS from optimistix (other losses; reverse-mode gradients, diffrax
``RecursiveCheckpointAdjoint`` by default, ``DirectAdjoint`` on request), or an optax optimiser
(Adam ..., learning-rate schedule, gradient clipping). Every fit ends with one convergence test
(scaled gradient and step, :class:`jaxleaf._fit_solve.Convergence`): ``stopped`` is
"converged", "max_steps" or "stalled", and ``ok`` is true only when converged. Profile-likelihood
intervals: :mod:`jaxleaf._fit_profile`.

Two settings:

1. a **fixed tissue** (a :class:`Tissue`: a VirtualLeaf leaf from ``read_leafml``, a snapshot, a
   generated tissue): one solve from the tissue's chemicals at ``t0`` saving at the data times;
2. a **growing tissue**: :func:`record_history` runs a :class:`Simulation` once and records each
   growth step's geometry and topology, packed at ONE common capacity so every step has the same
   shapes (:class:`GrowthHistory`). The fit replays the chemistry over that history with the
   mechanics held fixed (geometry under ``stop_gradient``): per step, integrate over ``rd_dt`` on
   that step's geometry, then carry the chemicals to the next step's cells with the division map
   (daughters inherit the parent's concentration: a gather with a precomputed parent index; wall
   amounts: a weighted gather reproducing :func:`jaxleaf._topology.remap_wall_state`) and the
   dilution factor of :class:`jaxleaf._chemistry.Chemistry`. Gradients flow through the chemistry
   of the growing tissue, not through the mechanics. With a model's own housekeeping (growth
   decided by the chemistry) the recorded history is the one of the parameters it was recorded
   with; :class:`jaxleaf.ConstantGrowth` histories do not depend on the chemistry at all.

Parameters are optimised in a transformed space: positive rates as ``log``, bounded ones through a
sigmoid (``lo + (hi - lo) * sigmoid(u)``, or in log space for ``scale = "log"`` bounds), free ones
as they are. Target data (:func:`read_data`): CSV with columns ``time, cell, chemical, value`` (or
``x, y`` instead of ``cell``: matched to the nearest cell centroid, e.g. from a segmented image;
optional ``sigma`` per row), or ``.npz`` with the same columns or a dense ``values (T, C, n)`` with
``times``; missing values (NaN, or absent rows) are masked out of the loss.

Uncertainty (:func:`uncertainty`): the Gauss-Newton curvature ``J^T J`` of the residuals at the
optimum, with ``J`` from ``jax.jacfwd`` (diffrax ``ForwardMode``) in the transformed space,
inverted into a covariance (with a ``sigma`` column: ``(J^T J)^-1``, and the chi-square
``SSR`` per degree of freedom reported; without: scaled by the residual variance
``s^2 = SSR / (n_obs - n_params)``), mapped to the parameters by the delta method; flagged
unreliable unless the fit converged. Caveat: this is a local, linearised estimate; it assumes
Gaussian, independent noise of equal variance (or the given ``sigma``), a model that can fit the
data, and an identifiable optimum (the profiles of :mod:`jaxleaf._fit_profile` do not assume
the loss is quadratic). Strongly correlated parameters show up as large standard errors and
correlations near +-1 (reported): such parameters are not separately determined by the data, only a
combination of them is (fit fewer parameters, or measure other times/cells).

A failed solve during the fit (max steps, non-finite values) gives a NaN loss: Levenberg-Marquardt
refuses that trial step (and raises its damping), BFGS's line search backtracks, and optax
updates are skipped (``optax.apply_if_finite``, counted in ``FitResult.skipped``), instead of
stepping on a made-up residual.

Synthetic data for the shipped fit files: ``python -m jaxleaf._fit --make-synthetic FIT.toml``
(the ``[synthetic]`` section: true values, times, noise, seed).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
import sys
import time as _time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._chemistry import Chemistry, SolverConfig, canonical_model, make_context, solve_raw
from .._precision import require_x64
from .._state import TissueState, pack
from .._tissue import Tissue, polygon_moments
from ..models._base import AbstractModel
from .solve import GTOL, XTOL, Convergence

ADJOINTS = {
    "recursive": diffrax.RecursiveCheckpointAdjoint,
    "direct": diffrax.DirectAdjoint,
    "forward": diffrax.ForwardMode,  # jacfwd (uncertainty); no reverse mode
}
LOSSES = ("mse", "sse", "log_mse", "huber")
SCHEDULES = ("constant", "warmup_cosine", "cosine", "exponential")
DATA_COLUMNS = ("time", "cell", "x", "y", "chemical", "value", "sigma")


class FitError(ValueError):
    """A fit cannot be set up. ``str(err)`` is one line ``<file>: <key>: <message>`` (file and
    key left out when unknown)."""

    def __init__(self, message: str, key: str | None = None, file=None):
        self.file = None if file is None else str(file)
        self.key = key
        self.message = message
        parts = [p for p in (self.file, key) if p]
        super().__init__(": ".join(parts + [message]))

    def located(self, file, key: str | None = None) -> FitError:
        """The same error, naming ``file`` (and ``key`` when it had none)."""
        return FitError(self.message, self.key or key, file)


# ====================================================================== parameters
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


# ====================================================================== data
def read_data(source) -> dict:
    """Target data as columns ``{name: (rows,) array}``.

    ``source``: a CSV path (header ``time, cell, chemical, value`` or ``time, x, y, chemical,
    value``, optional ``sigma``; empty or ``nan`` values are missing), a ``.npz`` path (the same
    columns as arrays, or dense ``values (T, C, n)`` + ``times (T,)`` + optional ``chemicals``), or
    a dict of the columns. Raises :class:`FitError` naming the file and row.
    """
    if isinstance(source, dict):
        cols = {k: np.asarray(v) for k, v in source.items()}
        return _check_columns(cols, "<data>")
    p = Path(source)
    if not p.is_file():
        raise FitError(f"no such data file: {p}", "data.file")
    if p.suffix.lower() == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                raw = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise FitError(f"{p}: cannot read .npz: {e}", "data.file") from None
        if "values" in raw:
            raw = _dense_to_columns(raw, p)
        return _check_columns(raw, p)
    cols = read_csv_columns(p, DATA_COLUMNS, "chemical", "time, cell, chemical, value")
    out = {h: np.asarray(v, object if h == "chemical" else float) for h, v in cols.items()}
    return _check_columns(out, p)


def read_csv_columns(p, allowed, text_column: str, header: str) -> dict:
    """Columns of the CSV data file ``p`` (``#`` lines skipped) as lists: ``text_column`` as
    strings, the others as floats (empty: NaN). Every problem is one :class:`FitError` line
    naming the file (and line and column); ``header`` is the header the message suggests."""
    try:
        with open(p, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError) as e:
        raise FitError(f"{p}: cannot read: {e}", "data.file") from None
    if not rows:
        raise FitError(f"{p}: empty data file (expected a header '{header}')", "data.file")
    head = [h.strip().lower() for h in rows[0]]
    unknown = [h for h in head if h not in allowed]
    if unknown:
        raise FitError(f"{p}: unknown column {unknown[0]!r}; allowed: {', '.join(allowed)}",
                       "data.file")
    cols: dict[str, list] = {h: [] for h in head}
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(head):
            raise FitError(f"{p}: line {i}: {len(r)} fields, the header has {len(head)}",
                           "data.file")
        for h, v in zip(head, r):
            v = v.strip()
            if h == text_column:
                cols[h].append(v)
                continue
            try:
                cols[h].append(float(v) if v else math.nan)
            except ValueError:
                raise FitError(f"{p}: line {i}: column {h!r}: {v!r} is not a number",
                               "data.file") from None
    return cols


def _dense_to_columns(raw, p) -> dict:
    vals = np.asarray(raw["values"], float)
    if vals.ndim != 3 or "times" not in raw:
        raise FitError(f"{p}: dense data needs values (T, C, n) and times (T,)", "data.file")
    T, C, n = vals.shape
    names = list(raw["chemicals"]) if "chemicals" in raw else list(range(n))
    ti, ci, ki = np.meshgrid(np.arange(T), np.arange(C), np.arange(n), indexing="ij")
    return {"time": np.asarray(raw["times"], float)[ti.ravel()], "cell": ci.ravel().astype(float),
            "chemical": np.asarray([names[k] for k in ki.ravel()], object),
            "value": vals.ravel()}


def _check_columns(cols: dict, p) -> dict:
    unknown = [k for k in cols if k not in DATA_COLUMNS]
    if unknown:
        raise FitError(f"{p}: unknown column {unknown[0]!r}; allowed: {', '.join(DATA_COLUMNS)}",
                       "data.file")
    for need in ("time", "chemical", "value"):
        if need not in cols:
            raise FitError(f"{p}: missing column {need!r} (need time, cell or x/y, chemical, "
                           "value)", "data.file")
    has_cell, has_xy = "cell" in cols, ("x" in cols and "y" in cols)
    if has_cell == has_xy:
        raise FitError(f"{p}: give either a 'cell' column or 'x' and 'y' columns", "data.file")
    n = len(cols["value"])
    if any(len(v) != n for v in cols.values()):
        raise FitError(f"{p}: columns of different lengths", "data.file")
    if n == 0:
        raise FitError(f"{p}: empty data (no rows)", "data.file")
    out = {k: (np.asarray(v, object) if k == "chemical" else np.asarray(v, float))
           for k, v in cols.items()}
    for k in ("time",) + (("cell",) if has_cell else ("x", "y")):
        bad = ~np.isfinite(out[k])
        if bad.any():
            i = int(np.argmax(bad))
            raise FitError(f"{p}: row {i + 1}: {k} is missing or not finite", "data.file")
    if has_cell:
        c = out["cell"]
        if np.any(c != np.round(c)) or np.any(c < 0):
            i = int(np.argmax((c != np.round(c)) | (c < 0)))
            raise FitError(f"{p}: row {i + 1}: cell {c[i]:g} is not a cell index (>= 0 integer)",
                           "data.file")
    if "sigma" in out:
        s = out["sigma"]
        bad = np.isfinite(out["value"]) & ~(np.isfinite(s) & (s > 0))
        if bad.any():
            i = int(np.argmax(bad))
            raise FitError(f"{p}: row {i + 1}: sigma must be > 0", "data.file")
    if not np.isfinite(out["value"]).any():
        raise FitError(f"{p}: no observations (every value is missing)", "data.file")
    out["_file"] = str(p)
    return out


class Targets(NamedTuple):
    """Dense targets over the prediction grid: ``obs``, ``mask``, ``weight`` ``(T, C, n)`` (the
    forward model's ``T`` saved times) and the observation rows ``(t, cell, chem)`` for reports."""

    obs: np.ndarray
    mask: np.ndarray
    weight: np.ndarray
    rows: np.ndarray  # (n_obs, 3) int
    times: np.ndarray  # (T,) the prediction times
    sigma_given: bool = False  # the data had a sigma column (weights are 1 / sigma)


def _chem_index(chem_names, v, row, p) -> int:
    if isinstance(v, (int, np.integer)) or (isinstance(v, float) and v == int(v)):
        k = int(v)
    elif isinstance(v, str) and v.strip().lstrip("-").isdigit():
        k = int(v)
    else:
        v = str(v).strip()
        if v not in chem_names:
            raise FitError(f"{p}: row {row + 1}: unknown chemical {v!r}; the model has "
                           f"{', '.join(chem_names)}", "data")
        return chem_names.index(v)
    if not 0 <= k < len(chem_names):
        raise FitError(f"{p}: row {row + 1}: chemical index {k} out of range (the model has "
                       f"{len(chem_names)}: {', '.join(chem_names)})", "data")
    return k


def centroids(t: Tissue) -> np.ndarray:
    """``(C, 2)`` area centroids of the cells of a host tissue."""
    return np.array([polygon_moments(t.pos[r])[1] for r in t.cells], float)


def build_targets(cols: dict, chem_names, times: np.ndarray, n_cells, capacity: int,
                  cell_centres: Callable[[int], np.ndarray] | None = None,
                  time_tol: float = 1e-6) -> Targets:
    """Match data columns to the prediction grid ``times (T,)``: each row's time must be one of
    ``times`` (relative tolerance ``time_tol``), its cell exist at that time (``n_cells[t]``), or
    its position ``x, y`` lie within the tissue (nearest centroid, ``cell_centres(t) (C_t, 2)``).
    Duplicate ``(time, cell, chemical)`` rows are averaged (weight ``sqrt(count) / sigma``)."""
    p = cols.get("_file", "<data>")
    times = np.asarray(times, float)
    T, n = len(times), len(chem_names)
    tt = np.asarray(cols["time"], float)
    scale = max(1.0, float(np.max(np.abs(times))) if T else 1.0)
    dist = np.abs(tt[:, None] - times[None, :])
    ti = np.argmin(dist, axis=1)
    bad = dist[np.arange(len(tt)), ti] > time_tol * scale
    if bad.any():
        i = int(np.argmax(bad))
        shown = ", ".join(f"{x:g}" for x in times[:12]) + (" ..." if T > 12 else "")
        raise FitError(f"{p}: row {i + 1}: time {tt[i]:g} is not a time the model is saved at "
                       f"({shown})", "data")
    value = np.asarray(cols["value"], float)
    sigma = np.asarray(cols.get("sigma", np.ones_like(value)), float)
    keep = np.isfinite(value)
    if "cell" in cols:
        cell = np.asarray(cols["cell"], float).astype(int)
        for i in np.nonzero(keep)[0]:
            if cell[i] >= n_cells[ti[i]]:
                raise FitError(f"{p}: row {i + 1}: cell {cell[i]} does not exist at time "
                               f"{tt[i]:g} (the tissue has {n_cells[ti[i]]} cells, 0.."
                               f"{n_cells[ti[i]] - 1})", "data")
    else:
        xy = np.stack([cols["x"], cols["y"]], axis=1)
        cell = np.zeros(len(tt), int)
        for k in np.unique(ti[keep]):
            cen = cell_centres(int(k))
            sel = np.nonzero(keep & (ti == k))[0]
            d = np.linalg.norm(xy[sel, None, :] - cen[None], axis=2)
            j = np.argmin(d, axis=1)
            spacing = np.sqrt(np.mean(np.sum((cen - cen.mean(0)) ** 2, 1)) / max(len(cen), 1)) \
                * 4 if len(cen) > 1 else np.inf
            far = d[np.arange(len(sel)), j] > max(spacing, 1e-12)
            if far.any():
                i = int(sel[np.argmax(far)])
                raise FitError(f"{p}: row {i + 1}: position ({xy[i, 0]:g}, {xy[i, 1]:g}) is not "
                               "near any cell of the tissue", "data")
            cell[sel] = j
    chem = np.array([_chem_index(list(chem_names), v, i, p) if keep[i] else 0
                     for i, v in enumerate(cols["chemical"])], int)
    if not keep.any():
        raise FitError(f"{p}: no observations (every value is missing)", "data")
    obs = np.zeros((T, capacity, n))
    cnt = np.zeros((T, capacity, n))
    ivar = np.zeros((T, capacity, n))
    idx = (ti[keep], cell[keep], chem[keep])
    np.add.at(obs, idx, value[keep])
    np.add.at(cnt, idx, 1.0)
    np.add.at(ivar, idx, 1.0 / sigma[keep] ** 2)
    mask = cnt > 0
    obs = np.where(mask, obs / np.maximum(cnt, 1), 0.0)
    # Mean of k rows with variances s_i^2 has variance sum(s_i^2) / k^2 ~ 1 / sum(1 / s_i^2)
    # for equal s_i; weight = 1 / (its standard deviation).
    weight = np.where(mask, np.sqrt(ivar), 0.0)
    rows = np.argwhere(mask)
    return Targets(obs=obs, mask=mask, weight=weight, rows=rows, times=times,
                   sigma_given="sigma" in cols)


def loss_weights(tg: Targets, loss: str) -> Targets:
    """Targets with the weights the loss needs: ``1 / sigma`` on concentrations; for
    ``log_mse`` with a sigma column ``value / sigma`` (the standard deviation of a log
    concentration is ``sigma / value``)."""
    if loss == "log_mse" and tg.sigma_given:
        return tg._replace(weight=tg.weight * np.abs(tg.obs))
    return tg


# ====================================================================== forward models
def make_adjoint(adjoint) -> diffrax.AbstractAdjoint:
    """The diffrax adjoint for ``adjoint``: a name of :data:`ADJOINTS` (what fit files give) or a
    ``diffrax.AbstractAdjoint`` instance (used as it is)."""
    if isinstance(adjoint, diffrax.AbstractAdjoint):
        return adjoint
    return ADJOINTS[adjoint]()


def _solve(model, ctx, y0, t0, ts, cfg: SolverConfig, adjoint):
    """The engine's solve (:func:`jaxleaf._chemistry.solve_raw`) saving at ``ts`` with a
    selectable adjoint. Returns ``((chem (T, C, n), wall (T, W, 2, nw)), ok)``."""
    sol, ok = solve_raw(model, ctx, y0, t0, ts[-1], cfg, saveat=diffrax.SaveAt(ts=ts),
                        adjoint=make_adjoint(adjoint))
    return sol.ys, ok


class FixedTissue(eqx.Module):
    """Setting 1: a fixed tissue; predictions at ``ts`` from ``chem0`` at ``t0``."""

    state: TissueState
    fields: dict
    chem0: jnp.ndarray
    wall0: jnp.ndarray
    t0: jnp.ndarray
    ts: jnp.ndarray

    def predict(self, model, cfg: SolverConfig, adjoint):
        """``(chem (T, C, n), ok)``."""
        state = jax.lax.stop_gradient(self.state)
        with jax.named_scope("fit.fixed_solve"):
            ctx = make_context(model, state, self.fields)
            (c, _), ok = _solve(model, ctx, (self.chem0, self.wall0), self.t0, self.ts, cfg,
                                adjoint)
        return c, ok


class Replay(eqx.Module):
    """Setting 2 (device part of a :class:`GrowthHistory`): K recorded steps stacked on a
    leading axis, all at one capacity. Predictions: ``(K + 1, C, n)``, index 0 the initial
    chemicals, index ``k + 1`` the chemicals after step ``k``'s solve."""

    states: TissueState  # (K, ...)
    fields: dict  # name -> (K, C)
    parent: jnp.ndarray  # (K, C) int: previous step's cell of each cell, sentinel C
    ratio: jnp.ndarray  # (K, C) dilution factor applied before the solve
    wall_idx: jnp.ndarray  # (K, W, 2, M) int into the previous wall sides (flat W*2), sentinel
    wall_w: jnp.ndarray  # (K, W, 2, M)
    t0: jnp.ndarray  # (K,)
    t1: jnp.ndarray  # (K,)
    chem0: jnp.ndarray  # (C, n)
    wall0: jnp.ndarray  # (W, 2, nw)

    def predict(self, model, cfg: SolverConfig, adjoint):
        C, n = self.chem0.shape

        def body(carry, x):
            c, w = carry
            st, f, parent, ratio, widx, ww, t0, t1 = x
            st = jax.lax.stop_gradient(st)
            with jax.named_scope("fit.division_map"):
                ext = jnp.concatenate([c, jnp.zeros((1, n), c.dtype)], axis=0)
                c = ext[parent] * ratio[:, None]
                c = jnp.where(st.cell_mask[:, None], c, 0.0)
                W, _, nw = w.shape
                wext = jnp.concatenate([w.reshape(W * 2, nw), jnp.zeros((1, nw), w.dtype)])
                w = jnp.sum(wext[widx] * ww[..., None], axis=-2)
            with jax.named_scope("fit.step_solve"):
                ctx = make_context(model, st, f)
                (cs, ws), ok = _solve(model, ctx, (c, w), t0, t1[None], cfg, adjoint)
            return (cs[0], ws[0]), (cs[0], ok)

        xs = (self.states, self.fields, self.parent, self.ratio, self.wall_idx, self.wall_w,
              self.t0, self.t1)
        _, (cs, oks) = jax.lax.scan(body, (self.chem0, self.wall0), xs)
        return jnp.concatenate([self.chem0[None], cs], axis=0), jnp.all(oks)


@dataclasses.dataclass
class GrowthHistory:
    """A recorded growth run for replaying its chemistry (see the module docstring).

    Attributes:
        replay: the device :class:`Replay` (stacked states at one capacity).
        tissues: host tissue of each step at its solve (relaxed geometry), for positions and
            counts; ``n_cells[k]`` their cell counts (index 0: the initial tissue, as step 0's).
        times: ``(K + 1,)`` prediction times (initial, then the end of each step's solve).
        chem_end: ``(K, n_k, n_chem)`` the simulation's own chemicals after each solve (host list),
            for checking the replay.
        chem_names: cell chemical names.
    """

    replay: Replay
    tissues: list
    times: np.ndarray
    n_cells: list
    chem_end: list
    chem_names: tuple

    @property
    def n_steps(self) -> int:
        return len(self.tissues)

    @property
    def capacity(self) -> int:
        return int(self.replay.chem0.shape[0])


class _Recorder:
    """Wraps a :class:`Chemistry` inside a Simulation and records each solve's inputs."""

    def __init__(self, inner: Chemistry):
        self.inner = inner
        self.records: list = []

    @property
    def housekeeping(self):
        return self.inner.housekeeping

    def solve(self, state, step):
        inner = self.inner
        t = inner._tissue
        n, C = t.n_cells, state.cell_mask.shape[0]
        ref = inner.dilution_reference(n, n, step)  # raises as the solve would
        copy = t.copy()
        copy.pos = np.array(state.pos, np.float64)[: t.n_nodes]
        copy.cell["target_area"] = np.array(state.target_area, np.float64)[:n]
        fields = {k: np.asarray(v)[:n].copy() for k, v in inner.fields(C).items()}
        W = len(t.topology.wall_keys)
        rec = dict(tissue=copy, topo=t.topology, ref=ref, fields=fields, t0=float(state.time),
                   chem_start=np.array(state.chem)[:n], wall_start=np.array(state.wall_chem)[:W],
                   divisions=[])
        new_state, info = inner.solve(state, step)
        rec["t1"] = float(new_state.time)
        rec["chem_end"] = np.array(new_state.chem)[:n]
        self.records.append(rec)
        return new_state, info

    def on_divide(self, tissue, divisions):
        self.records[-1]["divisions"] = [(int(d.parent), int(d.daughter)) for d in divisions]
        self.inner.on_divide(tissue, divisions)


def _wall_lengths_host(topo, pos) -> np.ndarray:
    d = pos[topo.he_next] - pos[topo.he_node]
    ln = np.hypot(d[:, 0], d[:, 1]) * (topo.he_side == 0)
    return np.bincount(topo.he_wall, ln, minlength=len(topo.wall_keys))


def _wall_map(old_topo, new_topo, new_pos, parent_of):
    """The linear map of :func:`jaxleaf._topology.remap_wall_state` as lists of
    ``(new wall, new side) -> [(old wall * 2 + old side, weight)]``: old walls between a pair of
    parent cells pool (oriented to the pair), new walls of that pair share by length; a new wall
    between two daughters of one parent starts empty."""

    def pair(a, b):
        return (min(a, b), max(a, b)) if (a >= 0 and b >= 0) else (max(a, b), -1)

    pooled: dict = {}
    for j, key in enumerate(old_topo.wall_keys):
        a, b = key[0], key[1]
        pk = pair(a, b)
        flip = pk[0] != a
        pooled.setdefault(pk, []).append((j, flip))
    new_len = _wall_lengths_host(new_topo, new_pos)
    groups: dict = {}
    for w, key in enumerate(new_topo.wall_keys):
        a, b = key[0], key[1]
        pa = int(parent_of[a])
        pb = int(parent_of[b]) if b >= 0 else -1
        groups.setdefault(pair(pa, pb), []).append((w, pa))
    out = [[[], []] for _ in new_topo.wall_keys]
    for pk, members in groups.items():
        total = float(sum(new_len[w] for w, _ in members)) or 1.0
        src = pooled.get(pk)
        if src is None or pk[0] == pk[1]:
            continue
        for w, pa in members:
            frac = new_len[w] / total
            for s in (0, 1):
                ps = s if pa == pk[0] else 1 - s  # side in the pair's orientation
                for j, flip in src:
                    out[w][s].append((2 * j + (1 - ps if flip else ps), frac))
    return out


def record_history(sim, steps: int, max_cells: int | None = None, progress: bool = False,
                   stream=None) -> GrowthHistory:
    """Run ``sim`` (a :class:`Simulation` with a :class:`Chemistry`) for ``steps`` growth steps,
    recording each step's geometry, topology, fields, dilution and division map, and pack them at
    one common capacity (the largest the run needed) into a :class:`GrowthHistory`."""
    chem = sim.chemistry
    if not isinstance(chem, Chemistry):
        raise FitError("record_history needs a Simulation with a Chemistry (chemistry effect on)",
                       "chemistry")
    rec = _Recorder(chem)
    sim.chemistry = rec
    t = sim.tissue
    post = []
    try:
        for k in range(int(steps)):
            sim.step()
            post.append((t.topology, t.pos.copy()))
            if progress:
                (stream or sys.stderr).write(f"\rrecording growth: step {k + 1}/{steps}, "
                                             f"{t.n_cells} cells   ")
            if max_cells is not None and t.n_cells >= max_cells:
                break
    finally:
        sim.chemistry = chem
        if progress:
            (stream or sys.stderr).write("\n")
    records = rec.records
    if not records:
        raise FitError("the growth history is empty (run.steps = 0?)", "run.steps")
    return _build_history(records, post, sim.state.capacity, chem)


def _build_history(records, post, cap, chem: Chemistry) -> GrowthHistory:
    K = len(records)
    states = [pack(r["tissue"], cap) for r in records]
    big = states[0].capacity
    for s in states[1:]:
        big = big.grow(s.capacity)
    states = [s if s.capacity == big else pack(r["tissue"], big)
              for s, r in zip(states, records)]
    C, W = big.C, big.W
    n_chem = records[0]["chem_start"].shape[1]
    nw = records[0]["wall_start"].shape[-1]
    parent = np.full((K, C), C, np.int32)
    ratio = np.ones((K, C))
    maps = []
    for k, r in enumerate(records):
        n = r["tissue"].n_cells
        if k == 0:
            parent[0, :n] = np.arange(n)
            maps.append(None)
        else:
            prev = records[k - 1]
            po = list(range(prev["tissue"].n_cells)) + [p for p, _ in prev["divisions"]]
            if len(po) != n:
                raise FitError(f"growth history: step {k} has {n} cells, the division map "
                               f"gives {len(po)}", "growth")
            parent[k, :n] = po
            topo_new, pos_new = post[k - 1]
            changed = (len(po) != prev["tissue"].n_cells or
                       len(pos_new) != prev["tissue"].n_nodes)
            maps.append(_wall_map(prev["topo"], topo_new, pos_new, po) if changed else None)
        a = r["tissue"].areas()
        ref = r["ref"]
        ok = (ref > 0) & (a > 0)
        if chem.cfg.convention == "physical":
            ratio[k, :n] = np.where(ok, ref / np.where(ok, a, 1.0), 1.0)
    M = max([1] + [len(lst) for m in maps if m is not None for w in m for lst in w])
    sentinel = 2 * W
    widx = np.full((K, W, 2, M), sentinel, np.int32)
    ww = np.zeros((K, W, 2, M))
    for k, m in enumerate(maps):
        nwall = len(records[k]["topo"].wall_keys)
        if m is None:
            for s in (0, 1):
                widx[k, :nwall, s, 0] = 2 * np.arange(nwall) + s
                ww[k, :nwall, s, 0] = 1.0
            continue
        for w, sides in enumerate(m):
            for s, lst in enumerate(sides):
                for q, (j, f) in enumerate(lst):
                    widx[k, w, s, q] = j
                    ww[k, w, s, q] = f
    fields = {}
    for f in chem.model.cell_fields:
        arr = np.zeros((K, C))
        for k, r in enumerate(records):
            v = r["fields"][f]
            arr[k, : len(v)] = v
        fields[f] = jnp.asarray(arr)
    chem0 = np.zeros((C, n_chem))
    chem0[: records[0]["tissue"].n_cells] = records[0]["chem_start"]
    wall0 = np.zeros((W, 2, nw))
    wall0[: len(records[0]["wall_start"])] = records[0]["wall_start"]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    replay = Replay(states=stacked, fields=fields, parent=jnp.asarray(parent),
                    ratio=jnp.asarray(ratio), wall_idx=jnp.asarray(widx), wall_w=jnp.asarray(ww),
                    t0=jnp.asarray([r["t0"] for r in records], float),
                    t1=jnp.asarray([r["t1"] for r in records], float),
                    chem0=jnp.asarray(chem0), wall0=jnp.asarray(wall0))
    times = np.asarray([records[0]["t0"]] + [r["t1"] for r in records])
    tissues = [r["tissue"] for r in records]
    n_cells = [tissues[0].n_cells] + [tt.n_cells for tt in tissues]
    return GrowthHistory(replay=replay, tissues=tissues, times=times, n_cells=n_cells,
                         chem_end=[r["chem_end"] for r in records],
                         chem_names=tuple(tissues[0].chem_names))


def replay(model: AbstractModel, history: GrowthHistory, cfg: SolverConfig | None = None,
           adjoint: str | diffrax.AbstractAdjoint = "recursive"):
    """The chemistry replayed over a recorded history: ``(chem (K + 1, C, n), ok)``."""
    cfg = cfg or SolverConfig()
    return _predict_jit(canonical_model(model), history.replay, cfg, adjoint)


@eqx.filter_jit
def _predict_jit(model, source, cfg, adjoint):
    return source.predict(model, cfg, adjoint)


# ====================================================================== the problem
class Problem(eqx.Module):
    """Everything the loss needs: the base model (fixed parameters), the forward source
    (:class:`FixedTissue` or :class:`Replay`), the fitted specs and static options."""

    model: AbstractModel
    source: eqx.Module
    specs: tuple = eqx.field(static=True)
    cfg: SolverConfig = eqx.field(static=True)
    loss: str = eqx.field(static=True, default="mse")
    adjoint: str | diffrax.AbstractAdjoint = eqx.field(static=True, default="recursive")
    huber_delta: float = eqx.field(static=True, default=1.0)
    log_eps: float = eqx.field(static=True, default=1e-12)

    def model_at(self, u):
        return set_values(self.model, self.specs, _theta(self.specs, u))

    def predict(self, u):
        """``(pred (T, C, n), ok)`` at transformed parameters ``u (P,)``."""
        return self.source.predict(self.model_at(u), self.cfg, self.adjoint)

    def residuals(self, u, targets):
        """Weighted residuals ``(T, C, n)`` (zero where masked) and ``ok``."""
        pred, ok = self.predict(u)
        return self.residuals_of(pred, targets), ok

    def residuals_of(self, pred, targets):
        """Weighted residuals ``(T, C, n)`` of predictions ``pred``."""
        obs, mask, weight = targets
        if self.loss == "log_mse":
            e = self.log_eps
            safe = jnp.where(mask & (pred > -e), pred, 1.0)
            r = jnp.where(mask, jnp.log(safe + e) - jnp.log(jnp.where(mask, obs, 1.0) + e), 0.0)
        else:
            r = jnp.where(mask, pred - obs, 0.0)
        return r * weight

    def value(self, u, targets):
        r, ok = self.residuals(u, targets)
        n = jnp.maximum(jnp.sum(targets[1]), 1)
        if self.loss == "huber":
            val = jnp.sum(jnp.where(targets[1], optax.losses.huber_loss(
                r, delta=self.huber_delta), 0.0)) / n
        elif self.loss == "sse":
            val = jnp.sum(r * r)
        else:
            val = jnp.sum(r * r) / n
        return jnp.where(ok, val, jnp.nan)


@eqx.filter_jit
def _value_and_grad(u, targets, problem):
    return jax.value_and_grad(problem.value)(u, targets)


def _make_step(batched_targets: bool):
    def one(u, opt_state, targets, problem, opt):
        val, g = jax.value_and_grad(problem.value)(u, targets)
        updates, opt_state = opt.update(g, opt_state, u)
        return optax.apply_updates(u, updates), opt_state, val, g

    @eqx.filter_jit
    def step(u, opt_state, targets, problem, opt):
        ax = 0 if batched_targets else None
        return jax.vmap(lambda uu, ss, tt: one(uu, ss, tt, problem, opt),
                        in_axes=(0, 0, ax))(u, opt_state, targets)

    return step


_STEPS = {True: _make_step(True), False: _make_step(False)}
_OPTIMIZERS: dict = {}


def make_optimizer(optimizer=None, learning_rate: float | Callable = 0.05,
                   schedule: str | None = "warmup_cosine", steps: int = 300,
                   warmup_steps: int | None = None, end_fraction: float = 0.01,
                   clip: float | None = 1.0, max_bad_steps: int = 20):
    """The optax transformation of a fit (cached, so equal settings reuse the compiled step).

    ``optimizer``: an optax factory taking a learning rate (default ``optax.adam``) or a ready
    ``GradientTransformation`` (then ``learning_rate``/``schedule`` are ignored).
    ``learning_rate``: peak rate, or an optax schedule (callable). ``schedule``: "constant",
    "warmup_cosine" (linear warm-up over ``warmup_steps`` (default 5 % of ``steps``), cosine decay
    to ``end_fraction * learning_rate``), "cosine", "exponential" (to ``end_fraction``).
    ``clip``: global-norm gradient clipping (``None``/0: off). Updates from non-finite losses
    (failed solves) are skipped (``optax.apply_if_finite``), at most ``max_bad_steps`` in a row.
    """
    key = (optimizer, learning_rate, schedule, int(steps), warmup_steps, float(end_fraction),
           clip, int(max_bad_steps))
    try:
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _OPTIMIZERS:
        return _OPTIMIZERS[key]
    if isinstance(optimizer, optax.GradientTransformation):
        base = optimizer
    else:
        factory = optax.adam if optimizer is None else optimizer
        if callable(learning_rate):
            lr = learning_rate
        else:
            peak = float(learning_rate)
            sched = schedule or "constant"
            if sched not in SCHEDULES:
                raise FitError(f"unknown schedule {sched!r}; allowed: {', '.join(SCHEDULES)}",
                               "fit.schedule")
            steps = max(int(steps), 2)
            if sched == "constant":
                lr = peak
            elif sched == "warmup_cosine":
                wu = int(max(1, round(0.05 * steps))) if warmup_steps is None else int(warmup_steps)
                lr = optax.warmup_cosine_decay_schedule(0.0, peak, min(wu, steps - 1), steps,
                                                        peak * end_fraction)
            elif sched == "cosine":
                lr = optax.cosine_decay_schedule(peak, steps, alpha=end_fraction)
            else:
                lr = optax.exponential_decay(peak, steps, end_fraction)
        base = factory(lr)
    chain = [optax.clip_by_global_norm(float(clip))] if clip else []
    opt = optax.apply_if_finite(optax.chain(*chain, base), max_bad_steps)
    if key is not None:
        _OPTIMIZERS[key] = opt
    return opt


# ====================================================================== results
@dataclasses.dataclass
class Uncertainty:
    """Gauss-Newton estimate at the optimum (see the module docstring for the caveats).

    ``stderr``: parameter standard errors (delta method); ``stderr_u``: in the transformed space
    (for log-fitted rates a relative error: ``value * exp(+-stderr_u)``); ``covariance`` and
    ``correlation`` ``(P, P)`` of the parameters; ``residual_variance`` ``s^2`` (SSR / dof of the
    weighted residuals: chi-square per degree of freedom when the data give ``sigma``); ``dof``;
    ``jtj_eigenvalues`` and ``condition`` (of the correlation-scaled ``J^T J``); ``identifiable``
    per parameter (finite, relative error below 50 %, no correlation above 0.99 in magnitude);
    ``sigma_given``: the data's ``sigma`` is taken as the noise (covariance ``(J^T J)^-1``),
    otherwise the noise is assumed equal for every observation and estimated (``s^2 (J^T J)^-1``);
    ``reliable``: computed at a converged optimum."""

    stderr: np.ndarray
    stderr_u: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    residual_variance: float
    dof: int
    jtj_eigenvalues: np.ndarray
    condition: float
    identifiable: np.ndarray
    sigma_given: bool = False
    chi2: float = math.nan
    reliable: bool = True

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.sigma_given else math.nan

    def chi2_check(self) -> str:
        """"" when chi-square per dof is plausible for ``dof`` (within 3.3 standard deviations
        of 1, normal approximation), else what it suggests."""
        if not self.sigma_given:
            return ""
        z = (self.chi2 - self.dof) / math.sqrt(2 * self.dof)
        if z > 3.3:
            return ("larger than the noise explains: sigma is too small or the model does not fit "
                    "the data; the standard errors are too small")
        if z < -3.3:
            return "smaller than expected: sigma is too large; the standard errors are too large"
        return ""


@dataclasses.dataclass
class FitResult:
    """Outcome of :func:`fit`.

    Attributes:
        names: fitted parameter names; values / start: ``(P,)`` fitted and starting values;
        params: ``{name: value}``; model: the model with the fitted values;
        loss: the loss at ``values``; losses: ``(iterations,)`` loss after each iteration;
        lrs: learning rates (optax solvers; NaN otherwise); steps: iterations run;
        stopped: "converged" | "max_steps" | "stalled" (:class:`Convergence`); convergence: the
        test's numbers and thresholds; solver: "lm" | "bfgs" | optax's name;
        skipped: updates skipped (non-finite loss, optax); ok: converged and the final solve
        succeeded; u: transformed values;
        observed / predicted: ``(n_obs,)`` at the data points, rows ``(n_obs, 3)`` (time index,
        cell, chemical) with times and chem_names; loss_name: the loss;
        uncertainty: :class:`Uncertainty` or None; profiles: :func:`profile` results or None;
        wall_s: seconds; members / n_at_best: all members of a multi-start and how many reached
        the best optimum (:func:`best_of`).
    """

    names: tuple
    values: np.ndarray
    start: np.ndarray
    model: AbstractModel
    loss: float
    losses: np.ndarray
    lrs: np.ndarray
    steps: int
    stopped: str
    skipped: int
    ok: bool
    u: np.ndarray
    specs: tuple
    observed: np.ndarray
    predicted: np.ndarray
    rows: np.ndarray
    times: np.ndarray
    chem_names: tuple
    uncertainty: Uncertainty | None = None
    wall_s: float = 0.0
    members: list | None = None  # all members of a multi-start run (fit_batch via the CLI)
    convergence: Convergence | None = None
    solver: str = "lm"
    loss_name: str = "mse"
    n_at_best: int | None = None
    profiles: dict | None = None
    quantity: str = "chemical"  # what the data columns are ("observable" for shape fits)
    interrupted: bool = False  # Ctrl-C stopped the fit or its profiles
    problem: object = dataclasses.field(default=None, repr=False)  # for profile()
    targets: object = dataclasses.field(default=None, repr=False)  # (device, host) targets

    @property
    def params(self) -> dict:
        return dict(zip(self.names, map(float, self.values)))

    @property
    def stderr(self) -> dict:
        if self.uncertainty is None:
            return {}
        return dict(zip(self.names, map(float, self.uncertainty.stderr)))

    @property
    def converged(self) -> bool:
        return self.stopped == "converged"

    def warnings(self) -> list:
        """One line per thing a reader must know: not converged, unreliable errors, a chi-square
        that does not match sigma, a failed final solve."""
        out = []
        if not self.converged:
            c = self.convergence
            out.append(f"WARNING: the fit did not converge (stopped: {self.stopped}"
                       + (f"; {c.describe()}" if c is not None else "") +
                       "): the values are not an optimum; raise fit.steps, try other starts, "
                       "or optimizer = \"lm\"")
        elif not self.ok:
            out.append("WARNING: the chemistry solve failed at the result")
        if self.interrupted:
            out.append("WARNING: interrupted (Ctrl-C): " + (
                "the values are the best point reached so far" if self.stopped == "interrupted"
                else "the profiles were not finished and are left out"))
        unc = self.uncertainty
        if unc is not None and not unc.reliable:
            out.append("WARNING: standard errors are UNRELIABLE (computed at a point that is not "
                       "a converged optimum)")
        if unc is not None and unc.chi2_check():
            out.append(f"WARNING: chi-square per degree of freedom {unc.chi2_per_dof:.3g} is "
                       f"{unc.chi2_check()}")
        for name, pr in (self.profiles or {}).items():
            if not all(math.isfinite(x) for x in pr["interval"]):
                out.append(f"WARNING: the profile of {name} does not reach the 95 % level on "
                           "one side or both within its grid: the data do not bound it there "
                           "(its Gauss-Newton interval is not to be trusted; see profile.png)")
        return out

    def noise_line(self) -> str:
        unc = self.uncertainty
        if unc is None:
            return ""
        if unc.sigma_given:
            return (f"  noise: sigma from the data; chi-square {unc.chi2:.4g} for {unc.dof} "
                    f"degrees of freedom (chi2/dof {unc.chi2_per_dof:.3g}; ~1 when sigma is "
                    "right)")
        if self.loss_name == "log_mse":
            sd = math.sqrt(unc.residual_variance)
            return (f"  noise: no sigma column; assumed equal in log (relative noise) for every "
                    f"observation, estimated from the residuals: s = {sd:.3g} in log")
        return (f"  noise: no sigma column; assumed equal (absolute) for every observation, "
                f"estimated from the residuals: s = {math.sqrt(unc.residual_variance):.3g}. "
                "For multiplicative (relative) noise use loss = \"log_mse\"")

    def summary(self) -> str:
        c = self.convergence
        lines = [f"fit: loss {self.loss:.6g} ({self.loss_name}) after {self.steps} iterations of "
                 f"{self.solver} (stopped: {self.stopped}"
                 f"{f', {self.skipped} skipped' if self.skipped else ''})"]
        if c is not None:
            lines.append(f"  convergence: {c.describe()}")
            if c.at_bound:
                lines.append(f"  at a bound (the gradient pushes outwards; left out of the test): "
                             f"{', '.join(c.at_bound)}")
        if self.members and len(self.members) > 1:
            nc = sum(m.converged for m in self.members)
            lines.append(f"  multi-start: {len(self.members)} starts, {nc} converged, "
                         f"{self.n_at_best} reached the best optimum (loss within "
                         f"{BEST_RTOL:g} relative, or values within {BEST_UTOL:g} in log)")
        unc = self.uncertainty
        for i, n in enumerate(self.names):
            s = f"  {n:24s} {self.values[i]:.6g}  (start {self.start[i]:.4g})"
            if unc is not None:
                se = unc.stderr[i]
                rel = se / abs(self.values[i]) if self.values[i] else math.inf
                s += f"  +- {se:.3g} ({100 * rel:.2g} %)"
                if not unc.reliable:
                    s += "  UNRELIABLE (not converged)"
                elif not unc.identifiable[i]:
                    s += "  NOT IDENTIFIABLE from these data"
            if self.profiles and n in self.profiles:
                lo, hi = (f"{x:.4g}" if math.isfinite(x) else "open"
                          for x in self.profiles[n]["interval"])
                s += f"  profile 95 %: [{lo}, {hi}]"
            lines.append(s)
        if unc is not None and len(self.names) > 1:
            P = len(self.names)
            worst = max(((abs(unc.correlation[i, j]), i, j) for i in range(P)
                         for j in range(i + 1, P)), default=(0, 0, 0))
            lines.append(f"  largest correlation {self.names[worst[1]]} ~ "
                         f"{self.names[worst[2]]}: {unc.correlation[worst[1], worst[2]]:+.3f}; "
                         f"condition of J^T J {unc.condition:.3g}")
        if unc is not None:
            lines.append(self.noise_line())
        lines += self.warnings()
        return "\n".join(lines)

    def write(self, out) -> dict:
        """Write ``params.csv``, ``correlation.csv``, ``loss.csv``, ``predictions.csv``,
        ``loss.png``, ``predicted_vs_observed.png``, ``summary.txt`` (and ``profile.csv``,
        ``profile.png`` with profiles) to ``out``; returns ``{name: path}``."""
        return write_outputs(self, out)


BEST_RTOL = 1e-6  # members within this relative loss of the best reached the best optimum,
BEST_UTOL = 1e-4  # or within this of its values in the fitted (log) space (exact data: loss ~ 0)


def best_of(results: list) -> FitResult:
    """The best member of a multi-start (converged first, then the lowest loss), with
    ``members`` and ``n_at_best`` (converged members whose loss is within ``BEST_RTOL`` relative
    of the best, or whose fitted values are within ``BEST_UTOL`` of its in the transformed
    space) set."""
    def key(r):
        return (not r.converged, r.loss if math.isfinite(r.loss) else math.inf)

    best = min(results, key=key)
    tol = BEST_RTOL * abs(best.loss) + 1e-300
    best.n_at_best = sum(1 for r in results if r.converged and math.isfinite(r.loss) and (
        abs(r.loss - best.loss) <= tol or np.max(np.abs(r.u - best.u)) <= BEST_UTOL))
    best.members = results
    return best


class _Bar:
    """A hand-written progress bar on stderr (a line every 10 % when not a terminal)."""

    def __init__(self, total, stream=None, enabled=True, width=24, label="fit"):
        self.total, self.width, self.label = max(int(total), 1), width, label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every = max(1, self.total // 10)
        self.t0 = _time.perf_counter()

    def update(self, k, loss, best):
        if not self.enabled:
            return
        el = _time.perf_counter() - self.t0
        if self.tty:
            n = int(self.width * k / self.total)
            self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {k}/"
                              f"{self.total}  loss {loss:.4e}  best {best:.4e}  {el:.0f}s  ")
            self.stream.flush()
        elif k == 1 or k % self.every == 0:
            self.stream.write(f"{self.label} step {k}/{self.total} loss {loss:.4e} best "
                              f"{best:.4e} {el:.1f}s\n")
            self.stream.flush()

    def close(self):
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ====================================================================== fitting
def _source_and_targets(model, tissue_or_history, data, chemistry, fields, t0, capacity):
    """Forward source (FixedTissue / Replay), prediction times, targets builder."""
    chem_names = tuple(model.cell_chemicals)
    if isinstance(tissue_or_history, GrowthHistory):
        h = tissue_or_history
        cols = data if isinstance(data, dict) and "value" in data else read_data(data)

        def centres(k):
            return centroids(h.tissues[max(k - 1, 0)])

        tg = build_targets(cols, chem_names, h.times, h.n_cells, h.capacity, centres)
        return h.replay, tg
    if isinstance(tissue_or_history, TissueState):
        raise FitError("pass the host Tissue (not a packed TissueState): positions and fields "
                       "are read from it", "tissue")
    t = tissue_or_history
    if not isinstance(t, Tissue):
        raise FitError(f"expected a Tissue or a GrowthHistory, got {type(t).__name__}", "tissue")
    if tuple(t.chem_names) != chem_names or t.chem.shape[1] != len(chem_names):
        raise FitError(f"the tissue has chemicals {list(t.chem_names)}, model {model.name!r} "
                       f"needs {list(chem_names)} (call model.initial_conditions(tissue))",
                       "tissue")
    cols = data if isinstance(data, dict) and "value" in data else read_data(data)
    t0 = float(t.time if t0 is None else t0)
    times = np.unique(np.asarray(cols["time"], float)[np.isfinite(cols["value"])])
    if times.size and times[0] < t0 - 1e-12 * max(1.0, abs(t0)):
        raise FitError(f"data time {times[0]:g} is before the start time t0 = {t0:g}", "data")
    state = pack(t, headroom=1.0) if capacity is None else pack(t, capacity)
    C = state.cell_mask.shape[0]
    if fields is None:
        chemistry = chemistry or Chemistry(model)
        chemistry.bind(t)
        fields = chemistry.fields(C)
    tg = build_targets(cols, chem_names, times, [t.n_cells] * len(times), C,
                       lambda k: centroids(t))
    src = FixedTissue(state=state, fields={k: jnp.asarray(v) for k, v in fields.items()},
                      chem0=state.chem, wall0=state.wall_chem, t0=jnp.asarray(t0, float),
                      ts=jnp.asarray(times, float))
    return src, tg


def _solver_cfg(chemistry, solver, rtol, atol, max_steps, convention) -> SolverConfig:
    if chemistry is not None:
        c = chemistry.cfg
        return SolverConfig(solver=solver or c.solver, rtol=float(rtol or c.rtol),
                            atol=float(atol or c.atol), max_steps=int(max_steps or c.max_steps),
                            convention=convention or c.convention)
    return SolverConfig(solver=solver or "tsit5", rtol=float(rtol or 1e-6),
                        atol=float(atol or 1e-8), max_steps=int(max_steps or 4096),
                        convention=convention or "physical")


def setup(model: AbstractModel, tissue_or_history, data, params, bounds=None, *, loss="mse",
          adjoint="recursive", chemistry: Chemistry | None = None, fields=None, t0=None,
          solver=None, rtol=None, atol=None, max_steps=None, convention=None, capacity=None,
          huber_delta=1.0):
    """Validate everything and build ``(problem, targets)`` (see :func:`fit` for the args)."""
    require_x64("jaxleaf.fit")  # before the model's parameters are cast: fits are float64 only
    if loss not in LOSSES:
        raise FitError(f"unknown loss {loss!r}; allowed: {', '.join(LOSSES)}", "fit.loss")
    if not isinstance(adjoint, diffrax.AbstractAdjoint) and adjoint not in ("recursive",
                                                                           "direct"):
        raise FitError(f"unknown adjoint {adjoint!r}; allowed: recursive, direct or a "
                       "diffrax.AbstractAdjoint instance", "fit.adjoint")
    model = canonical_model(model)
    specs = param_specs(model, params, bounds)
    try:
        cfg = _solver_cfg(chemistry, solver, rtol, atol, max_steps, convention)
    except ValueError as e:
        raise FitError(str(e), "chemistry") from None
    source, targets = _source_and_targets(model, tissue_or_history, data, chemistry, fields, t0,
                                          capacity)
    problem = Problem(model=model, source=source, specs=specs, cfg=cfg, loss=loss,
                      adjoint=adjoint, huber_delta=float(huber_delta))
    return problem, loss_weights(targets, loss)


def _device_targets(tg: Targets):
    return (jnp.asarray(tg.obs), jnp.asarray(tg.mask), jnp.asarray(tg.weight))


OPTAX_OPTIMIZERS = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd,
                    "rmsprop": optax.rmsprop, "adabelief": optax.adabelief}
SOLVERS = ("auto", "lm", "bfgs") + tuple(OPTAX_OPTIMIZERS)
LSQ_LOSSES = ("mse", "sse", "log_mse")
LM_MAX_PARAMS = 12  # "few parameters": forward-mode Jacobians cost one tangent per parameter


def resolve_solver(optimizer, loss: str, n_params: int):
    """``(name, optax factory or transformation or None)`` for ``optimizer``: None / "auto"
    (Levenberg-Marquardt for least-squares losses with at most ``LM_MAX_PARAMS`` parameters,
    else BFGS), "lm", "bfgs", an optax name ("adam" ...), an optax factory or a
    ``GradientTransformation``."""
    if optimizer is None or optimizer == "auto":
        return ("lm" if loss in LSQ_LOSSES and n_params <= LM_MAX_PARAMS else "bfgs"), None
    if isinstance(optimizer, str):
        if optimizer == "lm" and loss not in LSQ_LOSSES:
            raise FitError(f"optimizer 'lm' needs a least-squares loss ({', '.join(LSQ_LOSSES)}"
                           f"), not {loss!r}; use 'bfgs'", "fit.optimizer")
        if optimizer in ("lm", "bfgs"):
            return optimizer, None
        if optimizer in OPTAX_OPTIMIZERS:
            return optimizer, OPTAX_OPTIMIZERS[optimizer]
        raise FitError(f"unknown optimizer {optimizer!r}; allowed: {', '.join(SOLVERS)}",
                       "fit.optimizer")
    if isinstance(optimizer, optax.GradientTransformation):
        return "optax", optimizer
    if callable(optimizer):
        return getattr(optimizer, "__name__", "optax"), optimizer
    raise FitError(f"optimizer must be a name ({', '.join(SOLVERS)}) or an optax optimiser",
                   "fit.optimizer")


def _loss_from_ssr(problem, ssr, n_obs):
    """The fit's loss from ``gn_eval``'s sum of squares (Huber: twice its sum)."""
    ssr = np.asarray(ssr, float)
    if problem.loss == "sse":
        return ssr
    if problem.loss == "huber":
        return ssr / (2 * np.maximum(n_obs, 1))
    return ssr / np.maximum(n_obs, 1)


def _start_failed(problem=None):
    msg = getattr(getattr(problem, "source", None), "failure_message", None)
    raise FitError(msg or "the chemistry solve fails (or gives non-finite values) at the "
                   "starting parameters: try other start values, a larger chemistry.max_steps "
                   "or solver = 'kvaerno5'", "fit.start")


def _optimise(problem, u0, targets, batched, opt, steps, tol, patience, loss_tol, bar):
    """Run the (vmapped) optax optimiser from ``u0 (S, P)``; returns best u (S, P), best loss
    (S,), losses (steps, S), why each member stopped ("max_steps" or "stalled": no relative
    improvement of ``tol`` over ``patience`` steps, or the loss below ``loss_tol``), skipped
    counts, steps run and the update taken from each best point (S,)."""
    S = u0.shape[0]
    patience = max(50, int(steps) // 5) if patience is None else max(int(patience), 1)
    u = jnp.asarray(u0)
    opt_state = jax.vmap(opt.init)(u)
    step = _STEPS[batched]
    best = np.full(S, np.inf)
    best_u = np.asarray(u0, float).copy()
    best_step = np.full(S, np.inf)
    hist, bests = [], []
    stopped = ["max_steps"] * S
    done = np.zeros(S, bool)
    skipped = np.zeros(S, int)
    k = 0
    try:  # Ctrl-C: stop with the best point so far ("interrupted")
        for k in range(1, int(steps) + 1):
            u_prev = np.asarray(u)
            u, opt_state, val, _ = step(u, opt_state, targets, problem, opt)
            val = np.asarray(val, float)
            if k == 1 and not np.isfinite(val[0]):
                _start_failed(problem)
            hist.append(val)
            fin = np.isfinite(val)
            skipped += (~fin) & ~done
            better = fin & (val < best) & ~done
            best_u[better] = u_prev[better]
            best[better] = val[better]
            best_step[better] = np.abs(np.asarray(u) - u_prev).max(axis=1)[better]
            bests.append(best.copy())
            shown = val[0] if S == 1 else np.nanmin(val)
            bar.update(k, float(shown), float(np.min(best)))
            for i in range(S):
                if done[i]:
                    continue
                if loss_tol and best[i] <= loss_tol:
                    done[i], stopped[i] = True, "stalled"
                elif tol and k > patience and np.isfinite(bests[-1 - patience][i]) and \
                        bests[-1 - patience][i] - best[i] <= tol * abs(best[i]):
                    done[i], stopped[i] = True, "stalled"
            if done.all():
                break
    except KeyboardInterrupt:
        if not hist:
            raise
        stopped = ["interrupted" if not d else w for d, w in zip(done, stopped)]
    return best_u, best, np.asarray(hist).reshape(-1, S), stopped, skipped, k, best_step


def _run(problem, tgs, dev, batched, u0, thetas, *, optimizer, steps, gtol, xtol, opt_args,
         clip, tol, patience, loss_tol, with_uncertainty, progress, stream, t_start, label):
    """Fit members ``u0 (S, P)`` with the resolved solver, test convergence at each result and
    build one :class:`FitResult` per member."""
    from .solve import Convergence, at_bound, bfgs, gn_eval, lm, scaled_gradient

    name, factory = resolve_solver(optimizer, problem.loss, len(problem.specs))
    S = u0.shape[0]
    n_obs = np.asarray([int(np.sum(t.mask)) for t in tgs])
    lrs = None
    skipped = np.zeros(S, int)
    bar = _Bar(steps, stream, progress, label=label)
    try:
        if name == "lm":
            res = lm(problem, u0, dev, batched, steps, gtol=gtol, xtol=xtol, bar=bar,
                     on_start_failure=lambda ok: None if ok[0] else _start_failed(problem))
            u_best, conv = res.u, res.conv
            ssr, g, H, ok, pred = res.ssr, res.g, res.H, res.ok, res.pred
            hist = _loss_from_ssr(problem, res.history, n_obs[None])
        else:
            if name == "bfgs":
                u_best, hist, conv = bfgs(problem, u0, dev, batched, steps, gtol=gtol,
                                          xtol=xtol, bar=bar)
            else:
                opt = make_optimizer(optimizer=factory, clip=clip, **opt_args)
                u_best, _, hist, why, skipped, k, bstep = _optimise(
                    problem, u0, dev, batched, opt, steps, tol, patience, loss_tol, bar)
                lrs = _lr_values(dict(opt_args, optimizer=factory), k)
                conv = [Convergence(grad=math.nan, step=float(bstep[i]), gtol=gtol, xtol=xtol,
                                    stopped=why[i], iterations=k, solver=name)
                        for i in range(S)]
            ssr, g, H, ok, pred = (np.array(x) for x in gn_eval(jnp.asarray(u_best), dev,
                                                                problem, batched))
            bound = at_bound(problem.specs, u_best, g)
            sg = scaled_gradient(np.where(bound, 0.0, g), np.where(bound[:, :, None], 0.0, H))
            for i, c in enumerate(conv):
                c.grad = float(sg[i])
                c.at_bound = tuple(sp.name for j, sp in enumerate(problem.specs) if bound[i, j])
                if c.stopped == "interrupted":
                    continue
                if c.grad <= gtol and c.step <= xtol and ok[i]:
                    c.stopped = "converged"
                elif c.stopped == "converged":  # BFGS stopped moving short of the optimum
                    c.stopped = "stalled"
    finally:
        bar.close()
    if lrs is None:
        lrs = np.full(hist.shape[0], np.nan)
    wall = _time.perf_counter() - t_start
    out = []
    for i in range(S):
        d = tuple(x[i] for x in dev) if batched else dev
        out.append(_finish(problem, tgs[i], d, u_best[i], thetas[i], hist[:, i], lrs, conv[i],
                           int(skipped[i]), float(ssr[i]), H[i], bool(ok[i]), pred[i],
                           with_uncertainty, wall, name))
    return out


def _lr_values(opt_args, steps):
    lr = opt_args.get("learning_rate", 0.05)
    if callable(lr):
        return np.asarray([float(lr(i)) for i in range(steps)])
    sched = opt_args.get("schedule") or "constant"
    if isinstance(opt_args.get("optimizer"), optax.GradientTransformation):
        return np.full(steps, np.nan)
    total = max(int(opt_args.get("steps", steps)), 2)
    peak, ef = float(lr), float(opt_args.get("end_fraction", 0.01))
    if sched == "constant":
        return np.full(steps, peak)
    if sched == "warmup_cosine":
        wu = opt_args.get("warmup_steps")
        wu = int(max(1, round(0.05 * total))) if wu is None else int(wu)
        f = optax.warmup_cosine_decay_schedule(0.0, peak, min(wu, total - 1), total, peak * ef)
    elif sched == "cosine":
        f = optax.cosine_decay_schedule(peak, total, alpha=ef)
    else:
        f = optax.exponential_decay(peak, total, ef)
    return np.asarray([float(f(i)) for i in range(steps)])


def _finish(problem, tg, dev_targets, u_best, start, losses, lrs, conv, skipped, ssr, H, ok,
            pred, with_uncertainty, wall_s, solver):
    n_obs = int(np.sum(tg.mask))
    unc = None
    if with_uncertainty:
        unc = _gauss_newton(problem, u_best, H, ssr, n_obs, tg.sigma_given,
                            reliable=conv.converged and ok)
    rows = tg.rows
    obs = tg.obs[rows[:, 0], rows[:, 1], rows[:, 2]]
    prd = np.asarray(pred)[rows[:, 0], rows[:, 1], rows[:, 2]]
    theta = np.asarray(_theta(problem.specs, jnp.asarray(u_best)))
    loss = float(_loss_from_ssr(problem, ssr, n_obs)) if ok else math.nan
    return FitResult(names=tuple(s.name for s in problem.specs), values=theta,
                     start=np.asarray(start, float),
                     model=set_values(problem.model, problem.specs, theta), loss=loss,
                     losses=np.asarray(losses), lrs=np.asarray(lrs), steps=conv.iterations,
                     stopped=conv.stopped, skipped=int(skipped), ok=bool(ok) and conv.converged,
                     u=np.asarray(u_best), specs=problem.specs, observed=obs, predicted=prd,
                     rows=rows, times=tg.times, chem_names=tuple(problem.model.cell_chemicals),
                     uncertainty=unc, wall_s=wall_s, convergence=conv, solver=solver,
                     loss_name=problem.loss, problem=problem, targets=(dev_targets, tg),
                     quantity=getattr(problem.model, "quantity", "chemical"))


def _starts(specs, start_values):
    theta = np.asarray(start_values, float).reshape(-1)
    if theta.shape[0] != len(specs):
        raise FitError(f"{theta.shape[0]} start values for {len(specs)} parameters", "fit.start")
    for s, v in zip(specs, theta):
        s.check(v)
    return np.asarray([s.to_u(v) for s, v in zip(specs, theta)])


_RUN_KEYS = ("optimizer", "learning_rate", "schedule", "steps", "warmup_steps", "end_fraction",
             "clip", "tol", "patience", "loss_tol", "gtol", "xtol", "uncertainty", "progress",
             "stream", "profile", "profile_points")
_SETUP_KEYS = ("loss", "adjoint", "chemistry", "fields", "t0", "solver", "rtol", "atol",
               "max_steps", "convention", "huber_delta", "capacity")


def fit(model: AbstractModel, tissue_or_history, data, params, bounds: dict | None = None, *,
        start: dict | None = None, loss: str = "mse", optimizer=None, steps: int = 300,
        gtol: float = GTOL, xtol: float = XTOL, learning_rate: float | Callable = 0.05,
        schedule: str | None = "warmup_cosine", warmup_steps: int | None = None,
        end_fraction: float = 0.01, clip: float | None = 1.0, tol: float | None = 1e-8,
        patience: int | None = None, loss_tol: float | None = None,
        adjoint: str | diffrax.AbstractAdjoint = "recursive",
        chemistry: Chemistry | None = None, fields: dict | None = None, t0: float | None = None,
        solver: str | diffrax.AbstractSolver | None = None, rtol: float | None = None,
        atol: float | None = None, max_steps: int | None = None, convention: str | None = None,
        huber_delta: float = 1.0,
        uncertainty: bool = True, profile=(), profile_points: int = 13,
        progress: bool = False, stream=None, capacity=None) -> FitResult:
    """Fit ``params`` of ``model`` to ``data`` through the chemistry solve.

    Args:
        model: a model (:mod:`jaxleaf.models`); its values are the fixed parameters and (unless
            ``start``) the starting point.
        tissue_or_history: a host :class:`Tissue` carrying the model's chemicals and fields
            (setting 1, fixed tissue, initial chemicals at ``t0`` = ``tissue.time``), or a
            :class:`GrowthHistory` from :func:`record_history` (setting 2).
        data: a CSV/.npz path or a dict of columns (:func:`read_data`); a ``sigma`` column
            weights the residuals (``1 / sigma``) and gives a chi-square.
        params: names to fit (``"D[0]"``, ``"aux_breakdown"``, VirtualLeaf's ``"transport"``...).
        bounds: ``{name: "positive" | "free" | [lo, hi] | {"lo", "hi", "scale"}}``; default
            "positive" (log space).
        start: ``{name: value}`` starting values overriding the model's.
        loss: "mse" (mean squared, default: equal absolute noise), "sse", "log_mse" (on log
            concentrations: multiplicative noise) or "huber".
        optimizer: "auto" / None (Levenberg-Marquardt for mse, sse and log_mse with at most
            ``LM_MAX_PARAMS`` parameters, else BFGS), "lm", "bfgs" (optimistix), an optax name
            ("adam", "adamw", "sgd", "rmsprop", "adabelief"), an optax factory or
            ``GradientTransformation`` (see :func:`make_optimizer`).
        steps: at most this many iterations (LM: residual + Jacobian evaluations; BFGS and
            optax: gradient evaluations).
        gtol, xtol: the convergence test (:class:`jaxleaf._fit_solve.Convergence`): scaled
            gradient and step, in the transformed (log) space.
        learning_rate, schedule, warmup_steps, end_fraction, clip: optax solvers only (Adam,
            warm-up cosine, clipping at global norm 1). tol, patience: optax solvers stop as
            "stalled" when the best loss improved by less than ``tol`` (relative) over
            ``patience`` steps (default ``max(50, steps // 5)``); ``loss_tol``: stop once the
            loss is below it. Neither counts as converged: the convergence test decides.
        adjoint: "recursive" (diffrax RecursiveCheckpointAdjoint, default), "direct" or a
            ``diffrax.AbstractAdjoint`` instance, for the reverse-mode gradients of BFGS and
            optax (LM and the uncertainty use forward mode).
        chemistry: a :class:`Chemistry` for solver options and fields (else solver, rtol, atol,
            max_steps, convention or the defaults; ``solver`` a name or a
            ``diffrax.AbstractSolver``); fields: padded ``cell_fields`` instead.
        uncertainty: compute the Gauss-Newton standard errors and correlations (flagged
            unreliable unless converged).
        profile: names of fitted parameters to profile (:func:`jaxleaf._fit_profile.profile`,
            ``profile_points`` points each) after a converged fit.
        progress: print a progress bar with the loss to ``stream`` (stderr).

    Returns: :class:`FitResult` (``ok`` only when converged). Raises :class:`FitError` for a bad
    setup (one line).
    """
    return fit_batch(model, tissue_or_history, data, params, bounds, starts=None, n_starts=1,
                     start=start, loss=loss, optimizer=optimizer, steps=steps, gtol=gtol,
                     xtol=xtol, learning_rate=learning_rate, schedule=schedule,
                     warmup_steps=warmup_steps, end_fraction=end_fraction, clip=clip, tol=tol,
                     patience=patience, loss_tol=loss_tol, adjoint=adjoint,
                     chemistry=chemistry, fields=fields, t0=t0, solver=solver, rtol=rtol,
                     atol=atol, max_steps=max_steps, convention=convention,
                     huber_delta=huber_delta, uncertainty=uncertainty, profile=profile,
                     profile_points=profile_points, progress=progress, stream=stream,
                     capacity=capacity)[0]


def _start_values(problem, start):
    theta = get_values(problem.model, problem.specs)
    start = dict(start or {})
    for i, s in enumerate(problem.specs):
        for key in (s.name, s.field):
            if key in start:
                v = np.asarray(start.pop(key), float).reshape(-1)
                if v.size != 1:
                    raise FitError(f"start value of {s.name!r} must be one number", "fit.start")
                theta[i] = float(v[0])
                break
    if start:
        raise FitError(f"start value given for {next(iter(start))!r}, which is not fitted",
                       "fit.start")
    return theta


def fit_batch(model: AbstractModel, tissue_or_history, data, params, bounds=None, *,
              starts=None, n_starts: int = 4, spread: float = 5.0, seed: int = 0,
              datasets: list | None = None, **kw) -> list:
    """Several fits at once, each solver iteration ``jax.vmap`` ped over the members.

    Either several starting points (``starts`` ``(S, P)`` parameter values, or ``n_starts``
    log-uniform within a factor ``spread`` of the model's values; the first is the model's) for
    one data set, or several ``datasets`` (paths or column dicts over the same tissue; all
    prediction times pooled) from one start. Returns one :class:`FitResult` per member (sorted as
    given; :func:`best_of` picks the best and counts the members that reached it). Keyword
    arguments as :func:`fit`. (Under vmap members step in lock-step: every solve runs as long as
    the slowest member's; see shared/JAX-NOTES.md on CPU vs GPU.)
    """
    t_start = _time.perf_counter()
    fit_kw = {k: kw.pop(k) for k in list(kw) if k in _SETUP_KEYS}
    start = kw.pop("start", None)
    run = run_options(kw, "fit_batch")
    if datasets:
        cols = [d if isinstance(d, dict) and "value" in d else read_data(d) for d in datasets]
        pooled = {"time": np.concatenate([c["time"] for c in cols]),
                  "chemical": np.concatenate([c["chemical"] for c in cols]),
                  "value": np.concatenate([c["value"] for c in cols])}
        key = "cell" if "cell" in cols[0] else None
        for c in cols:
            if ("cell" in c) != (key is not None):
                raise FitError("data sets mix cell indices and positions", "data")
            if ("sigma" in c) != ("sigma" in cols[0]):
                raise FitError("data sets mix rows with and without sigma", "data")
        for col in (["cell"] if key else ["x", "y"]) + (["sigma"] if "sigma" in cols[0] else []):
            pooled[col] = np.concatenate([c[col] for c in cols])
        problem, tg0 = setup(model, tissue_or_history, pooled, params, bounds, **fit_kw)
        tgs = []
        for c in cols:
            tgs.append(loss_weights(build_targets(dict(c), problem.model.cell_chemicals,
                                                  tg0.times,
                                                  *(_grid_info(tissue_or_history, tg0))),
                                    problem.loss))
        theta0 = _start_values(problem, start)
        u0 = np.tile(_starts(problem.specs, theta0), (len(tgs), 1))
        thetas = [theta0] * len(tgs)
        dev = tuple(jnp.stack([jnp.asarray(getattr(t, f)) for t in tgs])
                    for f in ("obs", "mask", "weight"))
        batched = True
    else:
        problem, tg = setup(model, tissue_or_history, data, params, bounds, **fit_kw)
        u0, thetas, tgs, dev = _one_dataset_members(problem, tg, start, starts, n_starts, spread,
                                                    seed)
        batched = False
    return _fit_members(problem, tgs, dev, batched, u0, thetas, t_start=t_start, **run)


def run_options(kw: dict, who: str) -> dict:
    """The solver, convergence, uncertainty and profile options of :func:`fit` taken out of
    ``kw`` (defaults filled) for :func:`_fit_members`; anything left over is a TypeError."""
    out = dict(unc=kw.pop("uncertainty", True), progress=kw.pop("progress", False),
               stream=kw.pop("stream", None), tol=kw.pop("tol", 1e-8),
               patience=kw.pop("patience", None), loss_tol=kw.pop("loss_tol", None),
               clip=kw.pop("clip", 1.0), optimizer=kw.pop("optimizer", None),
               gtol=float(kw.pop("gtol", GTOL)), xtol=float(kw.pop("xtol", XTOL)),
               prof=kw.pop("profile", ()) or (), prof_points=int(kw.pop("profile_points", 13)))
    out["opt_args"] = dict(learning_rate=kw.pop("learning_rate", 0.05),
                           schedule=kw.pop("schedule", "warmup_cosine"),
                           steps=kw.pop("steps", 300), warmup_steps=kw.pop("warmup_steps", None),
                           end_fraction=kw.pop("end_fraction", 0.01))
    if kw:
        raise TypeError(f"{who} got unexpected keyword arguments {sorted(kw)}")
    return out


def _one_dataset_members(problem, tg, start, starts, n_starts, spread, seed):
    """Starting points of a multi-start over one data set (``starts`` ``(S, P)`` values, or
    ``n_starts`` log-uniform within a factor ``spread`` of the start values, the first being
    them): ``(u0 (S, P), thetas, targets per member, device targets)``."""
    theta0 = _start_values(problem, start)
    if starts is None:
        rng = np.random.default_rng(seed)
        f = np.exp(rng.uniform(-math.log(spread), math.log(spread),
                               (max(int(n_starts), 1), len(theta0))))
        f[0] = 1.0
        starts = theta0[None] * f
        for i, s in enumerate(problem.specs):  # keep bounded starts inside their bounds
            if s.transform in ("sigmoid", "log_sigmoid"):
                w = 1e-3 * (s.hi - s.lo)
                starts[:, i] = np.clip(starts[:, i], s.lo + w, s.hi - w)
    starts = np.atleast_2d(np.asarray(starts, float))
    u0 = np.stack([_starts(problem.specs, th) for th in starts])
    return u0, list(starts), [tg] * len(starts), _device_targets(tg)


def _fit_members(problem, tgs, dev, batched, u0, thetas, *, t_start, unc, progress, stream, tol,
                 patience, loss_tol, clip, optimizer, gtol, xtol, prof, prof_points, opt_args):
    """Run the solver over the members of a built problem, then the profiles (the part of
    :func:`fit_batch` shared with other problems, e.g. :func:`jaxleaf._fit_shape.fit_shape`)."""
    names = [s.name for s in problem.specs]
    for n in prof:
        if n not in names:
            raise FitError(f"cannot profile {n!r}: it is not fitted (fitted: "
                           f"{', '.join(names)})", "fit.profile")
    if len(prof) > 2:
        raise FitError("profile one or two parameters", "fit.profile")
    S = u0.shape[0]
    out = _run(problem, tgs, dev, batched, u0, thetas, optimizer=optimizer,
               steps=int(opt_args["steps"]), gtol=gtol, xtol=xtol, opt_args=opt_args, clip=clip,
               tol=tol, patience=patience, loss_tol=loss_tol, with_uncertainty=unc,
               progress=progress, stream=stream, t_start=t_start,
               label="fit" if S == 1 else f"fit x{S}")
    if prof:
        from .profile import profile as _profile

        for r in out if S == 1 else [best_of(out)]:
            if r.converged and r.uncertainty is not None:
                try:
                    r.profiles = _profile(r, list(prof), points=prof_points, gtol=gtol,
                                          xtol=xtol, progress=progress, stream=stream)
                except KeyboardInterrupt:  # keep the fit, without its profiles
                    r.interrupted = True
                    break
    for r in out:
        r.interrupted = r.interrupted or r.stopped == "interrupted"
    return out


def _grid_info(tissue_or_history, tg0):
    """(n_cells per time, capacity, centres) for re-matching pooled data sets."""
    if isinstance(tissue_or_history, GrowthHistory):
        h = tissue_or_history
        return h.n_cells, h.capacity, lambda k: centroids(h.tissues[max(k - 1, 0)])
    t = tissue_or_history
    return [t.n_cells] * len(tg0.times), tg0.obs.shape[1], lambda k: centroids(t)


# ====================================================================== uncertainty
def uncertainty(problem: Problem, u, targets, sigma_given: bool = False) -> Uncertainty:
    """Gauss-Newton standard errors and correlations at transformed parameters ``u`` (see the
    module docstring for the assumptions). ``targets``: the device ``(obs, mask, weight)``;
    ``sigma_given``: the weights are ``1 / sigma`` of the noise (else it is estimated)."""
    from .solve import gn_eval

    ssr, _, H, _, _ = gn_eval(jnp.asarray(u)[None], targets, problem, False)
    return _gauss_newton(problem, u, np.asarray(H[0]), float(ssr[0]),
                         int(np.sum(np.asarray(targets[1]))), sigma_given)


def _gauss_newton(problem, u, jtj, ssr, n_obs, sigma_given=False, reliable=True) -> Uncertainty:
    u = jnp.asarray(u)
    jtj = np.asarray(jtj, float)
    P = jtj.shape[1]
    dof = max(n_obs - P, 1)
    s2 = float(ssr) / dof
    d = np.sqrt(np.maximum(np.diag(jtj), 0))
    dn = np.where(d > 0, d, 1.0)
    scaled = jtj / np.outer(dn, dn)
    eig = np.linalg.eigvalsh(scaled)
    cond = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    # sigma given: the weights are the noise, covariance (J^T J)^-1 and a chi-square test;
    # otherwise equal noise of unknown size, estimated by s^2 = SSR / dof
    cov_u = (1.0 if sigma_given else s2) * np.linalg.pinv(jtj, rcond=1e-14, hermitian=True)
    dtheta = np.asarray(jax.jacfwd(lambda uu: _theta(problem.specs, uu))(u)).diagonal()
    cov = cov_u * np.outer(dtheta, dtheta)
    se_u = np.sqrt(np.maximum(np.diag(cov_u), 0))
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    if np.any(d == 0):
        se_u = np.where(d == 0, np.inf, se_u)
        se = np.where(d == 0, np.inf, se)
    den = np.outer(se_u, se_u)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(den > 0, cov_u / den, 0.0)
    np.fill_diagonal(corr, 1.0)
    theta = np.asarray(_theta(problem.specs, u))
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(theta != 0, se / np.abs(theta), np.inf)
    off = np.abs(corr - np.eye(P))
    ident = np.isfinite(se) & (rel < 0.5) & (off.max(axis=1, initial=0.0) < 0.99)
    return Uncertainty(stderr=se, stderr_u=se_u, covariance=cov, correlation=corr,
                       residual_variance=s2, dof=dof, jtj_eigenvalues=eig, condition=cond,
                       identifiable=ident, sigma_given=bool(sigma_given),
                       chi2=float(ssr) if sigma_given else math.nan, reliable=bool(reliable))


# ====================================================================== outputs
def write_outputs(res: FitResult, out) -> dict:
    """Write the result files (see :meth:`FitResult.write`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    unc = res.uncertainty
    p = out / "params.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "start", "value", "stderr", "rel_stderr", "identifiable",
                    "reliable", "transform", "lo", "hi", "profile_lo", "profile_hi"])
        for i, s in enumerate(res.specs):
            se = float(unc.stderr[i]) if unc is not None else math.nan
            rel = se / abs(res.values[i]) if res.values[i] else math.nan
            pr = (res.profiles or {}).get(s.name)
            plo, phi = pr["interval"] if pr else (math.nan, math.nan)
            w.writerow([s.name, f"{res.start[i]:.10g}", f"{res.values[i]:.10g}", f"{se:.6g}",
                        f"{rel:.6g}", "" if unc is None else bool(unc.identifiable[i]),
                        "" if unc is None else bool(unc.reliable), s.transform, s.lo, s.hi,
                        f"{plo:.10g}", f"{phi:.10g}"])
    paths["params"] = p
    if unc is not None:
        p = out / "correlation.csv"
        with open(p, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([""] + list(res.names))
            for i, n in enumerate(res.names):
                w.writerow([n] + [f"{x:.6f}" for x in unc.correlation[i]])
        paths["correlation"] = p
    p = out / "loss.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "loss", "learning_rate"])
        for i, v in enumerate(res.losses):
            lr = res.lrs[i] if i < len(res.lrs) else math.nan
            w.writerow([i, f"{v:.10g}", f"{lr:.6g}"])
    paths["loss_csv"] = p
    p = out / "predictions.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "cell", res.quantity, "observed", "predicted"])
        for (ti, c, k), o, q in zip(res.rows, res.observed, res.predicted):
            w.writerow([f"{res.times[ti]:.10g}", int(c), res.chem_names[k], f"{o:.10g}",
                        f"{q:.10g}"])
    paths["predictions"] = p
    p = out / "summary.txt"
    caveat = ("Standard errors: Gauss-Newton curvature of the loss at the optimum (local, "
              "linearised; assumes independent Gaussian noise of equal variance, or the given "
              "sigma, a model that fits, and identifiable parameters; correlated parameters give "
              "large errors, see correlation.csv). They are reliable only for a converged fit. "
              "Profile intervals (profile.png) do not assume the loss is quadratic.")
    p.write_text(res.summary() + "\n\n" + caveat + "\n")
    paths["summary"] = p
    paths.update(_plots(res, out))
    if res.profiles:
        from .profile import write_profiles

        paths.update(write_profiles(res.profiles, out))
    return paths


def _plots(res: FitResult, out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    paths = {}
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    steps = np.arange(len(res.losses))
    fin = np.isfinite(res.losses) & (res.losses > 0)
    ax.semilogy(steps[fin], res.losses[fin], lw=1.2)
    ax.set_xlabel(f"iteration ({res.solver})")
    ax.set_ylabel("loss")
    ax.set_title("fit loss")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    p = out / "loss.png"
    fig.savefig(p)
    plt.close(fig)
    paths["loss_png"] = p
    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=100)
    for k, name in enumerate(res.chem_names):
        sel = res.rows[:, 2] == k
        if sel.any():
            ax.scatter(res.observed[sel], res.predicted[sel], s=10, alpha=0.7, label=name)
    lo = float(np.nanmin(np.concatenate([res.observed, res.predicted])))
    hi = float(np.nanmax(np.concatenate([res.observed, res.predicted])))
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    ax.set_xlabel("observed")
    ax.set_ylabel("predicted")
    ax.set_title("predicted vs observed")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "predicted_vs_observed.png"
    fig.savefig(p)
    plt.close(fig)
    paths["predicted_png"] = p
    return paths


# ====================================================================== synthetic data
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
        chemistry.bind(t)
        src = FixedTissue(state=state, fields=chemistry.fields(state.cell_mask.shape[0]),
                          chem0=state.chem, wall0=state.wall_chem,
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


def write_columns_csv(cols: dict, path, keys, text_column: str) -> Path:
    """Write the columns ``keys`` of ``cols`` as a CSV (atomically: a temporary file renamed over
    ``path``): ``text_column`` as text, ``cell`` as integers, other values ``%.12g`` (empty for
    a non-finite one)."""
    from .._atomic import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def cell(k, v):
        if k == text_column:
            return str(v)
        if k == "cell":
            return str(int(v))
        return "" if not np.isfinite(v) else f"{float(v):.12g}"

    def write(f):
        w = csv.writer(f)
        w.writerow(keys)
        for i in range(len(cols["value"])):
            w.writerow([cell(k, cols[k][i]) for k in keys])

    return atomic_write(path, write)


def write_data_csv(cols: dict, path) -> Path:
    """Write data columns as a CSV (``time, cell|x,y, chemical, value[, sigma]``)."""
    return write_columns_csv(cols, path, [k for k in DATA_COLUMNS if k in cols], "chemical")


def _main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m jaxleaf._fit",
                                description="Generate the synthetic data of a fit file.")
    p.add_argument("--make-synthetic", metavar="FIT.toml", required=True,
                   help="write the data file of FIT.toml from its [synthetic] section")
    a = p.parse_args(argv)
    from jaxleaf import enable_x64

    enable_x64()  # the synthetic data are made by float64 solves
    # Run as ``python -m jaxleaf._fit`` this module is ``__main__``: use the package's classes.
    from jaxleaf.fitting.cli import make_synthetic
    from jaxleaf.fitting.optimise import FitError as _FitError

    try:
        path = make_synthetic(a.make_synthetic)
    except _FitError as e:
        sys.stderr.write(f"jaxleaf: error: {e}\n")
        return 2
    print(f"wrote {path}")
    return 0


__all__ = ["fit", "fit_batch", "FitResult", "FitError", "Uncertainty", "GrowthHistory",
           "record_history", "replay", "read_data", "build_targets", "param_specs",
           "make_optimizer", "uncertainty", "write_outputs", "synthetic_columns",
           "write_data_csv", "ParamSpec", "Problem", "setup", "best_of", "resolve_solver",
           "Convergence", "loss_weights"]

if __name__ == "__main__":
    sys.exit(_main())
