"""The diffrax solve of the tissue ODE and the pure, differentiable API.

:func:`solve_raw` is the one ``diffrax.diffeqsolve`` call of the package: the configured solver
(:data:`SOLVERS`, :class:`SolverConfig`) with a PID controller whose error norm is the RMS over
live entries only (:class:`MaskedRMSNorm`; padding would otherwise loosen the tolerance, see
shared/JAX-NOTES.md), ``throw=False`` and an ``ok`` flag instead. :func:`integrate` (and
:func:`solve_chemistry`, :func:`rates`) wrap it for a fixed tissue: pure, jitted, differentiable
and vmappable. The growth-loop stage that raises on failure is
:class:`jaxleaf.chemistry.solver.Chemistry`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..arrays import AnyArray, Array, Bool, Float, Int, Scalar
from ..models._base import AbstractModel
from ..tissue.packing import TissueState
from .field import Context, VectorField, geometry_ok, make_context

CONVENTIONS = ("physical", "virtualleaf")
SOLVERS = {
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "kvaerno5": diffrax.Kvaerno5,
    "kvaerno3": diffrax.Kvaerno3,
    "bosh3": diffrax.Bosh3,
    "heun": diffrax.Heun,
    "euler": diffrax.Euler,
}


def make_solver(solver) -> diffrax.AbstractSolver:
    """The diffrax solver for ``solver``: a name of :data:`SOLVERS` (what scene and fit files
    give) or a ``diffrax.AbstractSolver`` instance (used as it is)."""
    return solver if isinstance(solver, diffrax.AbstractSolver) else SOLVERS[solver]()


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Static solver configuration (changing any of it recompiles).

    ``solver``: a name of :data:`SOLVERS` or a ``diffrax.AbstractSolver`` instance, e.g.
    ``diffrax.Kvaerno5(root_finder=...)`` (equinox modules compare by value, so an equal
    instance reuses the compiled solve)."""

    solver: str | diffrax.AbstractSolver = "tsit5"
    rtol: float = 1e-6
    atol: float = 1e-8
    max_steps: int = 4096
    convention: str = "physical"
    fixed: bool = False  # constant step size ``dt0`` (no error control), e.g. order tests

    def __post_init__(self):
        if isinstance(self.solver, diffrax.AbstractSolver):
            pass
        elif not isinstance(self.solver, str):
            raise ValueError(f"solver must be a name ({', '.join(SOLVERS)}) or a "
                             f"diffrax.AbstractSolver instance, got {type(self.solver).__name__}")
        elif self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {', '.join(SOLVERS)}")
        if self.convention not in CONVENTIONS:
            raise ValueError(f"unknown convention {self.convention!r}; choose one of "
                             f"{', '.join(CONVENTIONS)}")
        if (self.solver == "euler" or isinstance(self.solver, diffrax.Euler)) and not self.fixed:
            raise ValueError("solver 'euler' has no error estimate: give a fixed step (fixed_dt)")


class ChemSolution(NamedTuple):
    """Result of :func:`integrate`: solved ``chem`` ``(C, n_chem)`` and ``wall_chem``
    ``(W, 2, nw)``, ``ok`` (bool: solver succeeded and all live values finite), the diffrax
    ``result`` and the number of accepted/rejected steps."""

    chem: Float[Array, "*batch C n_chem"]
    wall_chem: Float[Array, "*batch W 2 nw"]
    ok: Bool[Array, "*batch"]
    result: diffrax.RESULTS
    num_steps: Int[Array, "*batch"]
    num_rejected: Int[Array, "*batch"]


class MaskedRMSNorm(eqx.Module):
    """``sqrt(sum(mask * e^2) / sum(mask))`` over a pytree of errors (``mask`` the same pytree)."""

    mask: tuple

    def __call__(self, err) -> jnp.ndarray:
        num = sum(jnp.sum(jnp.where(m, e * e, 0.0)) for e, m in zip(jax.tree.leaves(err),
                                                                       self.mask))
        den = sum(jnp.sum(m) for m in self.mask)
        return jnp.sqrt(num / jnp.maximum(den, 1))


def _masks(ctx: Context, y):
    c, w = y
    return (jnp.broadcast_to(ctx.cell.mask[:, None], c.shape),
            jnp.broadcast_to(ctx.side_mask[..., None], w.shape))


def solve_raw(model, ctx, y0, t0, t1, cfg: SolverConfig, dt0=None, saveat=None, adjoint=None):
    """The one diffrax call of the package: the tissue ODE from ``t0`` to ``t1`` with the
    configured solver, a PID controller on the masked RMS norm (or constant steps of ``dt0``),
    ``throw=False``. ``saveat`` defaults to ``SaveAt(t1=True)``, ``adjoint`` to diffrax's
    ``RecursiveCheckpointAdjoint`` (the fits pass others). Returns ``(solution, ok)``, ``ok``
    meaning: the solver succeeded and every live saved value is finite."""
    field = VectorField(cfg.convention)
    solver = make_solver(cfg.solver)
    if cfg.fixed:
        controller = diffrax.ConstantStepSize()
    else:
        controller = diffrax.PIDController(rtol=cfg.rtol, atol=cfg.atol,
                                           norm=MaskedRMSNorm(_masks(ctx, y0)))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), solver, t0, t1, dt0, y0, args=(model, ctx),
        saveat=saveat if saveat is not None else diffrax.SaveAt(t1=True),
        stepsize_controller=controller, max_steps=cfg.max_steps, throw=False,
        adjoint=adjoint if adjoint is not None else diffrax.RecursiveCheckpointAdjoint(),
    )
    c, w = sol.ys  # leading axis: the save times
    finite = (jnp.all(jnp.isfinite(jnp.where(ctx.cell.mask[:, None], c, 0.0)))
              & jnp.all(jnp.isfinite(jnp.where(ctx.side_mask[..., None], w, 0.0))))
    return sol, (sol.result == diffrax.RESULTS.successful) & finite & geometry_ok(ctx)


def _diffeqsolve(model, ctx, y0, t0, t1, cfg: SolverConfig, dt0=None):
    sol, ok = solve_raw(model, ctx, y0, t0, t1, cfg, dt0)
    return ChemSolution(chem=sol.ys[0][0], wall_chem=sol.ys[1][0], ok=ok, result=sol.result,
                        num_steps=sol.stats["num_accepted_steps"],
                        num_rejected=sol.stats["num_rejected_steps"])


def canonical_model(model: AbstractModel, dtype=None) -> AbstractModel:
    """Float leaves as strongly typed arrays (a Python float or a weakly typed array set with
    ``eqx.tree_at`` would otherwise retrace the jitted solve), in the state's float ``dtype`` when
    given (float64 parameters would otherwise promote a float32 ODE state)."""

    def fix(x):
        if isinstance(x, float) or (isinstance(x, (np.ndarray, np.floating)) and
                                    np.issubdtype(np.asarray(x).dtype, np.floating)):
            return jnp.asarray(x, dtype=dtype or float)
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            if dtype is not None and x.dtype != dtype:
                return jnp.asarray(x, dtype=dtype)
            if x.weak_type:
                return jnp.asarray(x, dtype=x.dtype)
        return x

    return jax.tree.map(fix, model)


# ---------------------------------------------------------------------- pure, differentiable API
@eqx.filter_jit
def _integrate_jit(model, state, fields, chem, wall_chem, t0, t1, dt0, cfg):
    ctx = make_context(model, state, fields)
    return _diffeqsolve(model, ctx, (chem, wall_chem), t0, t1, cfg, dt0)


def integrate(model: AbstractModel, state: TissueState, t1: Scalar, *, t0: Scalar = 0.0,
              chem: Float[AnyArray, "C n_chem"] | None = None,
              wall_chem: Float[AnyArray, "W 2 nw"] | None = None,
              fields: dict[str, Float[AnyArray, " C"]] | None = None,
              solver: str | diffrax.AbstractSolver = "tsit5",
              rtol: float = 1e-6, atol: float = 1e-8, max_steps: int = 4096,
              convention: str = "physical", dt0: float | None = None,
              fixed_dt: float | None = None) -> ChemSolution:
    """Solve the reaction-transport ODE of ``model`` on the fixed tissue ``state`` from ``t0`` to
    ``t1``; pure and differentiable (``jax.grad`` / ``eqx.filter_grad`` w.r.t. the model's
    parameters, ``chem``, ``wall_chem``; ``jax.vmap`` over stacked models).

    ``chem`` ``(C, n_chem)`` / ``wall_chem`` ``(W, 2, nw)`` default to the state's. ``fields``: the
    model's ``cell_fields`` as padded ``(C,)`` arrays. The tissue's geometry is frozen. Solver
    options as in :class:`SolverConfig` (``solver``: a name or a ``diffrax.AbstractSolver``);
    no error is raised here: check ``ok`` (under ``vmap`` it is elementwise). Gradients use
    diffrax's ``RecursiveCheckpointAdjoint``.
    """
    cfg = SolverConfig(solver=solver, rtol=float(rtol), atol=float(atol), max_steps=int(max_steps),
                       convention=convention, fixed=fixed_dt is not None)
    chem = state.data.chem if chem is None else chem
    wall_chem = state.data.wall_chem if wall_chem is None else wall_chem
    dt = state.data.pos.dtype
    h = fixed_dt if fixed_dt is not None else dt0
    h = None if h is None else jnp.asarray(h, dt)
    return _integrate_jit(canonical_model(model, state.data.pos.dtype), state, fields, chem,
                          wall_chem,
                          jnp.asarray(t0, dt),
                          jnp.asarray(t1, dt), h, cfg)


def solve_chemistry(model: AbstractModel, state: TissueState, t1: Scalar, **kw
                    ) -> tuple[Float[Array, "C n_chem"], Float[Array, "W 2 nw"]]:
    """:func:`integrate`, returning only the solved ``(chem, wall_chem)`` (for fitting)."""
    sol = integrate(model, state, t1, **kw)
    return sol.chem, sol.wall_chem


def rates(model: AbstractModel, state: TissueState,
          fields: dict[str, Float[AnyArray, " C"]] | None = None, convention: str = "physical"
          ) -> tuple[Float[Array, "C n_chem"], Float[Array, "W 2 nw"]]:
    """The vector field at the state's chemicals: ``(dchem/dt, dwall_chem/dt)`` (jitted)."""
    return _rates_jit(model, state, fields, convention)


@eqx.filter_jit
def _rates_jit(model, state, fields, convention):
    ctx = make_context(model, state, fields)
    return VectorField(convention)(0.0, (state.data.chem, state.data.wall_chem), (model, ctx))


__all__ = ["CONVENTIONS", "SOLVERS", "SolverConfig", "ChemSolution", "MaskedRMSNorm",
           "make_solver", "solve_raw", "canonical_model", "integrate", "solve_chemistry", "rates"]
