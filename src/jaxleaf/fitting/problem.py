"""The fitting problem: forward source, fitted parameters and loss in one :class:`Problem`, built
and validated by :func:`setup`; the losses (``mse``, ``sse``, ``log_mse``, ``huber``) and their
gradient.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..chemistry.solver import Chemistry, SolverConfig, canonical_model
from ..models._base import AbstractModel
from ..precision import require_x64
from ..tissue.packing import TissueState, pack
from ..tissue.tissue import Tissue
from .data import build_targets, centroids, loss_weights, read_data
from .errors import FitError
from .forward import FixedTissue, GrowthHistory
from .params import _theta, param_specs, set_values

LOSSES = ("mse", "sse", "log_mse", "huber")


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
    C = state.graph.cell_mask.shape[0]
    if fields is None:
        fields = (chemistry or Chemistry(model)).fields(t, C)
    tg = build_targets(cols, chem_names, times, [t.n_cells] * len(times), C,
                       lambda k: centroids(t))
    src = FixedTissue(state=state, fields={k: jnp.asarray(v) for k, v in fields.items()},
                      chem0=state.data.chem, wall0=state.data.wall_chem, t0=jnp.asarray(t0, float),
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
