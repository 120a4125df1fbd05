"""The reaction-transport system of a tissue: one ODE over cell and wall-side chemicals.

State of the ODE, one pytree: per-cell chemicals ``chem`` ``(C, n_chem)`` and per-wall-side
chemicals ``wall_chem`` ``(W, 2, nw)``. The vector field is assembled from a model
(:class:`jaxleaf.models.AbstractModel`):

    dc_i/dt = cell_dynamics(c)_i + (1 / a_i) * [ sum_walls L * (flux into i)
                                               + sum_margin walls L * boundary_flux
                                               + cytosolic exchange with i's membranes ]
    dw/dt   = wall_dynamics(c1, c2, w).membrane

with the wall sums lifted by ``jax.ops.segment_sum`` into the two cells of every wall. Cell values
are concentrations, wall values amounts, a flux across a wall is an amount per time proportional to
its length, so in a closed tissue (no sources, sinks or reactions) the total amount
``sum(c * area)`` is conserved to solver tolerance. ``convention="virtualleaf"`` reproduces
VirtualLeaf (Merks et al. 2011), which adds wall fluxes to the cell values without dividing by
area (cell values are then per-cell amounts and a big cell changes as fast as a small one).

Growth dilutes: with ``dilution=True`` (the default in the physical convention) the concentrations
are rescaled at the start of each solve by ``reference_area / area_now``, so amounts are carried
through relaxation and divisions (daughters share the parent's amount by area). The reference is
each cell's area when its concentrations were last set: the bound tissue's areas at
:meth:`Chemistry.bind` (the initial state, e.g. a LeafML file's geometry with its stored
concentrations), then the areas of each solve, split between daughters at divisions. So the
amounts ``sum(c * area)`` of the initial tissue are what the first solve starts from: the first
relaxation's area change is diluted like every later one.

Geometry (areas, wall lengths) is taken from the relaxed state and held constant over a solve.
Solver: diffrax, Tsit5 (default) / Dopri5 / Dopri8 / Kvaerno5 (stiff) with a PID controller whose
error norm is the RMS over *live* entries only (padding would otherwise loosen the tolerance, see
shared/JAX-NOTES.md); padded entries have zero derivative. A failed solve (max steps, non-finite
values) raises :class:`ChemistryError` naming the step, the cells and the chemical; NaNs are never
repaired silently (a VirtualLeaf defect).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..mechanics.geometry import cell_areas, wall_lengths
from ..mechanics.simulate import SimulationError
from ..models._base import AbstractModel, CellView, WallView
from ..tissue.packing import TissueState
from ..tissue.tissue import Tissue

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

#: Number of times the jitted solve has been traced (a no-recompile test reads it).
TRACE_COUNT = {"solve": 0, "integrate": 0}


class ChemistryError(SimulationError):
    """The chemistry solve failed; the message names the step, the cells and the chemical."""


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


class Context(NamedTuple):
    """Everything the vector field reads besides the ODE state (geometry frozen over a solve)."""

    cell: CellView
    wall: WallView
    wall_cells: jnp.ndarray  # (W, 2) int, sentinel C
    side_mask: jnp.ndarray  # (W, 2) bool: the side's cell is live
    inv_area: jnp.ndarray  # (C,) 1/area on live cells, 0 on padding


class ChemSolution(NamedTuple):
    """Result of :func:`integrate`: solved ``chem`` ``(C, n_chem)`` and ``wall_chem``
    ``(W, 2, nw)``, ``ok`` (bool: solver succeeded and all live values finite), the diffrax
    ``result`` and the number of accepted/rejected steps."""

    chem: jnp.ndarray
    wall_chem: jnp.ndarray
    ok: jnp.ndarray
    result: diffrax.RESULTS
    num_steps: jnp.ndarray
    num_rejected: jnp.ndarray


class MaskedRMSNorm(eqx.Module):
    """``sqrt(sum(mask * e^2) / sum(mask))`` over a pytree of errors (``mask`` the same pytree)."""

    mask: tuple

    def __call__(self, err) -> jnp.ndarray:
        num = sum(jnp.sum(jnp.where(m, e * e, 0.0)) for e, m in zip(jax.tree.leaves(err),
                                                                       self.mask))
        den = sum(jnp.sum(m) for m in self.mask)
        return jnp.sqrt(num / jnp.maximum(den, 1))


# ---------------------------------------------------------------------- context & vector field
def _safe_inv(x, ok):
    ok = ok & (x > 0)
    return jnp.where(ok, 1.0 / jnp.where(ok, x, 1.0), 0.0)


def make_context(model: AbstractModel, state: TissueState, fields: dict | None = None) -> Context:
    """Geometry and views of a (relaxed) state; ``fields`` the model's padded ``cell_fields``."""
    C = state.cell_mask.shape[0]
    dt = state.pos.dtype
    areas = cell_areas(state)
    lengths = wall_lengths(state)
    boundary = jax.ops.segment_sum((state.he_margin & state.he_mask).astype(jnp.int32),
                                   state.he_cell, C) > 0
    fields = dict(fields or {})
    for f in model.cell_fields:
        if f not in fields:
            raise ChemistryError(f"model {model.name!r} needs the per-cell field {f!r}: call "
                                 f"Chemistry.initial_conditions(tissue) or Chemistry.bind(tissue)")
        fields[f] = jnp.where(state.cell_mask, jnp.asarray(fields[f], dt), 0.0)
    cm = state.cell_mask
    cell = CellView(area=jnp.where(cm, areas, 0.0), cell_type=state.cell_type,
                    boundary=boundary & cm, mask=cm, target_area=state.target_area, fields=fields)
    wc = state.wall_cells
    live = (wc < C) & state.wall_mask[:, None]
    wall = WallView(length=jnp.where(state.wall_mask, lengths, 0.0),
                    inv_length=_safe_inv(lengths, state.wall_mask), wall_type=state.wall_type,
                    internal=live[:, 0] & live[:, 1], margin=live[:, 0] & ~live[:, 1],
                    mask=state.wall_mask)
    return Context(cell=cell, wall=wall, wall_cells=wc, side_mask=live,
                   inv_area=_safe_inv(areas, cm))


class VectorField(eqx.Module):
    """The ODE right-hand side ``(t, (chem, wall_chem), (model, ctx)) -> derivatives``."""

    convention: str = eqx.field(static=True, default="physical")

    def __call__(self, t, y, args):
        model, ctx = args
        c, w = y
        C, n = c.shape
        cm = ctx.cell.mask
        ext = jnp.concatenate([c, jnp.zeros((1, n), c.dtype)], axis=0)  # row C: outside/padding
        i1, i2 = ctx.wall_cells[:, 0], ctx.wall_cells[:, 1]
        c1, c2 = ext[i1], ext[i2]
        wall = ctx.wall
        L = wall.length[:, None]
        dc = model.cell_dynamics(c, ctx.cell)
        flux = jnp.where(wall.internal[:, None], model.transport(c1, c2, w, wall) * L, 0.0)
        bflux = jnp.where(wall.margin[:, None], model.boundary_flux(c1, w, wall) * L, 0.0)
        into1 = bflux - flux
        into2 = flux
        dw = jnp.zeros_like(w)
        if w.shape[-1] or model.wall_chemicals:
            rates = model.wall_dynamics(c1, c2, w, wall)
            dw = jnp.where(ctx.side_mask[..., None], rates.membrane, 0.0)
            if rates.cytosol is not None:
                cyt = jnp.where(ctx.side_mask[..., None], rates.cytosol, 0.0)
                into1 = into1 + cyt[:, 0]
                into2 = into2 + cyt[:, 1]
        amount = (jax.ops.segment_sum(into1, i1, num_segments=C)
                  + jax.ops.segment_sum(into2, i2, num_segments=C))
        if self.convention == "physical":
            amount = amount * ctx.inv_area[:, None]
        dc = jnp.where(cm[:, None], dc + amount, 0.0)
        return dc, dw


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


def geometry_ok(ctx: Context) -> jnp.ndarray:
    """``()`` bool: every live cell has a positive area and every live wall a positive length.

    The vector field guards ``1 / area`` and ``1 / length`` with a double ``where`` (so padding
    never makes NaN gradients), which would give a degenerate live cell or wall zero flux; this
    check makes such a solve fail instead (``ok`` False; :meth:`Chemistry.solve` names them)."""
    return (jnp.all(jnp.where(ctx.cell.mask, ctx.cell.area > 0, True))
            & jnp.all(jnp.where(ctx.wall.mask, ctx.wall.length > 0, True)))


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
    TRACE_COUNT["integrate"] += 1
    ctx = make_context(model, state, fields)
    return _diffeqsolve(model, ctx, (chem, wall_chem), t0, t1, cfg, dt0)


def integrate(model: AbstractModel, state: TissueState, t1, *, t0=0.0, chem=None, wall_chem=None,
              fields: dict | None = None, solver: str | diffrax.AbstractSolver = "tsit5",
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
    chem = state.chem if chem is None else chem
    wall_chem = state.wall_chem if wall_chem is None else wall_chem
    dt = state.pos.dtype
    h = fixed_dt if fixed_dt is not None else dt0
    h = None if h is None else jnp.asarray(h, dt)
    return _integrate_jit(canonical_model(model, state.pos.dtype), state, fields, chem, wall_chem,
                          jnp.asarray(t0, dt),
                          jnp.asarray(t1, dt), h, cfg)


def solve_chemistry(model: AbstractModel, state: TissueState, t1, **kw):
    """:func:`integrate`, returning only the solved ``(chem, wall_chem)`` (for fitting)."""
    sol = integrate(model, state, t1, **kw)
    return sol.chem, sol.wall_chem


def rates(model: AbstractModel, state: TissueState, fields: dict | None = None,
          convention: str = "physical"):
    """The vector field at the state's chemicals: ``(dchem/dt, dwall_chem/dt)`` (jitted)."""
    return _rates_jit(model, state, fields, convention)


@eqx.filter_jit
def _rates_jit(model, state, fields, convention):
    ctx = make_context(model, state, fields)
    return VectorField(convention)(0.0, (state.chem, state.wall_chem), (model, ctx))


# ---------------------------------------------------------------------- the growth-loop stage
@eqx.filter_jit
def _solve_step(model, state, fields, ref_area, cfg, rd_dt, dt0):
    TRACE_COUNT["solve"] += 1
    ctx = make_context(model, state, fields)
    chem = state.chem
    if cfg.convention == "physical":
        # Dilution by growth: carry amounts, not concentrations, through relaxation/divisions.
        a = ctx.cell.area
        ok = (ref_area > 0) & (a > 0)
        ratio = jnp.where(ok, ref_area / jnp.where(ok, a, 1.0), 1.0)
        chem = jnp.where(ctx.cell.mask[:, None], chem * ratio[:, None], chem)
    t0 = state.time
    sol = _diffeqsolve(model, ctx, (chem, state.wall_chem), t0, t0 + rd_dt, cfg, dt0)
    return sol, chem, ctx.cell.area


def _degenerate_geometry(state: TissueState) -> str:
    """'' or a description of the live cells with area <= 0 and live walls of length <= 0."""
    cm = np.asarray(state.cell_mask)
    a = np.asarray(cell_areas(state))
    wm = np.asarray(state.wall_mask)
    ln = np.asarray(wall_lengths(state))
    C = cm.shape[0]
    out = []
    cells = np.nonzero(cm & ~(a > 0))[0]
    if cells.size:
        out.append(f"cells {cells[:10].tolist()} have non-positive area "
                   f"{[float(f'{x:.3g}') for x in a[cells[:10]]]}")
    walls = np.nonzero(wm & ~(ln > 0))[0]
    if walls.size:
        wc = np.asarray(state.wall_cells)
        pairs = [(int(wc[w, 0]), int(wc[w, 1]) if wc[w, 1] < C else -1) for w in walls[:10]]
        out.append(f"walls {walls[:10].tolist()} (between cells {pairs}) have zero length")
    return "; ".join(out)


class Chemistry:
    """The chemistry stage of a :class:`jaxleaf.mechanics.simulate.Simulation`.

    Args:
        model: a model (:mod:`jaxleaf.models`).
        rd_dt: time integrated per growth step (VirtualLeaf ``rd_dt``).
        rtol, atol: PID controller tolerances (masked RMS norm over live entries).
        solver: "tsit5" (default), "dopri5", "dopri8", "kvaerno5" (stiff), ... (:data:`SOLVERS`,
            the names a scene file takes), or a ``diffrax.AbstractSolver`` instance.
        max_steps: bound on solver steps per growth step; exceeding it raises ChemistryError.
        convention: "physical" (concentrations, flux / area) or "virtualleaf" (no division by area).
        dilution: rescale concentrations by growth (amounts carried); default on for "physical".
        dt0: first step (``None``: chosen by diffrax).

    Use ``chemistry.initial_conditions(tissue)`` (or ``bind(tissue)`` for a tissue that already has
    its chemicals) before the run: it also binds the host tissue whose per-cell model fields
    (e.g. "source") are read at each solve.
    """

    #: Names accepted by :meth:`from_params` (VirtualLeaf's, plus jaxleaf's solver options).
    OPTION_NAMES = ("rd_dt", "ode_accuracy", "dt", "rtol", "atol", "solver", "max_steps",
                    "convention", "dilution")

    def __init__(self, model: AbstractModel, rd_dt: float = 1.0, rtol: float = 1e-6,
                 atol: float = 1e-8, solver: str | diffrax.AbstractSolver = "tsit5",
                 max_steps: int = 4096, convention: str = "physical",
                 dilution: bool | None = None, dt0: float | None = None):
        self.model = model
        self.rd_dt = float(rd_dt)
        self.cfg = SolverConfig(solver=solver, rtol=float(rtol), atol=float(atol),
                                max_steps=int(max_steps), convention=convention)
        self.dt0 = None if dt0 is None else float(dt0)
        self.dilution = (convention == "physical") if dilution is None else bool(dilution)
        if self.dilution and convention != "physical":
            raise ValueError("dilution needs convention='physical'")
        self._tissue = None
        self._ref_area = None  # host (C,) areas at the last solve, carried across divisions

    @classmethod
    def from_params(cls, model: AbstractModel, params: dict) -> Chemistry:
        """Build from VirtualLeaf-named options: ``rd_dt``, ``ode_accuracy`` (-> rtol), ``dt``
        (-> first step), plus ``rtol``, ``atol``, ``solver``, ``max_steps``, ``convention``,
        ``dilution``. Unknown names raise ValueError listing the allowed ones."""
        kw = {}
        for k, v in params.items():
            if k not in cls.OPTION_NAMES:
                raise ValueError(f"unknown chemistry option {k!r}; allowed: "
                                 f"{', '.join(cls.OPTION_NAMES)}")
            kw[{"ode_accuracy": "rtol", "dt": "dt0"}.get(k, k)] = v
        return cls(model, **kw)

    # ------------------------------------------------------------------ host side
    @property
    def housekeeping(self):
        """The model's housekeeping rule, for ``Simulation(housekeeping=...)``."""
        return self.model.housekeeping

    def bind(self, tissue: Tissue) -> None:
        """Remember the host tissue (modified in place by the Simulation) for the model's
        per-cell fields, and take its cell areas as the dilution reference: the tissue's
        concentrations are read as amounts ``c * area`` at *this* geometry, so bind the tissue
        in the state its chemicals describe (a Simulation is then built on it, as
        :meth:`jaxleaf.Scene.simulation` does)."""
        self._tissue = tissue
        self._ref_area = (np.asarray(tissue.areas(), float).copy() if self.dilution else None)

    def initial_conditions(self, tissue: Tissue, seed: int = 0, **kw) -> Tissue:
        """``model.initial_conditions(tissue, seed, **kw)``, then :meth:`bind`."""
        self.model.initial_conditions(tissue, seed=seed, **kw)
        self.bind(tissue)
        return tissue

    def fields(self, C: int) -> dict:
        """The model's per-cell fields from the bound tissue, padded to capacity ``C``."""
        out = {}
        for f in self.model.cell_fields:
            if self._tissue is None:
                raise ChemistryError(f"model {self.model.name!r} reads the per-cell field {f!r}: "
                                     "call Chemistry.initial_conditions(tissue) or bind(tissue)")
            v = np.zeros(C)
            src = np.asarray(self._tissue.cell.get(f, np.zeros(self._tissue.n_cells)), float)
            v[: len(src)] = src
            out[f] = jnp.asarray(v)
        return out

    def on_divide(self, tissue: Tissue, divisions: list) -> None:
        """After host divisions: split the dilution reference areas of parents between daughters
        (by their current areas), then let the model distribute chemicals/fields."""
        self._tissue = tissue
        if self._ref_area is not None and len(self._ref_area) + len(divisions) != tissue.n_cells:
            raise ChemistryError(f"on_divide: {len(divisions)} divisions of "
                                 f"{len(self._ref_area)} cells do not give the tissue's "
                                 f"{tissue.n_cells} cells (dilution reference areas lost)")
        if self._ref_area is not None:
            ref = list(self._ref_area)
            areas = tissue.areas()
            for d in divisions:
                p, q = d.parent, d.daughter
                tot = areas[p] + areas[q]
                r = ref[p]
                ref[p] = r * areas[p] / tot
                ref.append(r * areas[q] / tot)
            self._ref_area = np.asarray(ref)
        self.model.on_divide(tissue, divisions)

    # ------------------------------------------------------------------ device side
    def dilution_reference(self, C: int, n_live: int, step: int) -> np.ndarray:
        """``(C,)`` the cell areas of the last solve (or of the bound tissue) that this solve's
        dilution is relative to (zeros without dilution); raises :class:`ChemistryError`
        when they are missing or do not match the ``n_live`` cells."""
        ref = np.zeros(C)
        if self.dilution:
            # No silent fallback to "no dilution": without the reference the amounts of the
            # first relaxation (or of cells added behind on_divide's back) would be lost.
            if self._ref_area is None:
                raise ChemistryError(f"chemistry solve at step {step}: no dilution reference "
                                     "areas; call Chemistry.bind(tissue) (or "
                                     "initial_conditions) on the initial tissue before the run")
            if len(self._ref_area) != n_live:
                raise ChemistryError(f"chemistry solve at step {step}: {n_live} live cells but "
                                     f"{len(self._ref_area)} dilution reference areas (cells "
                                     "were added without Chemistry.on_divide)")
            ref[:n_live] = self._ref_area
        return ref

    def solve(self, state: TissueState, step: int):
        """Integrate over ``rd_dt`` from ``state.time``; returns ``(state, info)``.

        Raises ChemistryError (naming step, cells, chemical) if the solve fails.
        """
        C = state.cell_mask.shape[0]
        n_live = int(np.sum(np.asarray(state.cell_mask)))
        ref = self.dilution_reference(C, n_live, step)
        fields = self.fields(C)
        dt = state.pos.dtype
        sol, chem0, areas = _solve_step(canonical_model(self.model, state.pos.dtype), state, fields,
                                        jnp.asarray(ref, dt), self.cfg,
                                        jnp.asarray(self.rd_dt, dt),
                                        None if self.dt0 is None else jnp.asarray(self.dt0, dt))
        if not bool(sol.ok):
            state0 = eqx.tree_at(lambda s: s.chem, state, chem0)
            raise ChemistryError(self._diagnose(state0, fields, sol, step))
        if self.dilution:
            self._ref_area = np.asarray(areas[:n_live], float).copy()
        state = eqx.tree_at(lambda s: (s.chem, s.wall_chem, s.time), state,
                            (sol.chem, sol.wall_chem, state.time + self.rd_dt))
        return state, {"ode_steps": int(sol.num_steps), "ode_rejected": int(sol.num_rejected)}

    def _diagnose(self, state, fields, sol, step) -> str:
        names = (self._tissue.chem_names if self._tissue is not None
                 and len(self._tissue.chem_names) == state.chem.shape[1]
                 else self.model.cell_chemicals)
        n_live = int(np.sum(np.asarray(state.cell_mask)))
        geo = _degenerate_geometry(state)
        if geo:
            return (f"chemistry solve failed at step {step} (t = {float(state.time):g}): {geo}; "
                    "the fluxes of such a cell or wall are undefined (1 / area, 1 / length)")
        reason = diffrax.RESULTS[sol.result] if not bool(sol.result == diffrax.RESULTS.successful) \
            else "non-finite values"
        reason = reason or "non-finite values"
        c_end = np.asarray(sol.chem[:n_live])
        bad = ~np.isfinite(c_end)
        if bad.any():
            cells, chems = np.nonzero(bad)
            what = "non-finite values"
        else:
            dc, _ = rates(self.model, state, fields, self.cfg.convention)
            dc = np.asarray(dc[:n_live])
            c0 = np.asarray(state.chem[:n_live])
            bad = ~np.isfinite(dc)
            if bad.any():
                cells, chems = np.nonzero(bad)
                what = "non-finite rates"
            else:
                score = np.abs(dc) / (self.cfg.atol + self.cfg.rtol * np.abs(c0))
                flat = np.argsort(score, axis=None)[::-1][:5]
                flat = flat[score.ravel()[flat] >= 0.1 * score.max()]
                cells, chems = np.unravel_index(flat, score.shape)
                what = "fastest-changing values"
        cells_u = list(dict.fromkeys(int(x) for x in cells))[:10]
        chem_u = list(dict.fromkeys(names[int(j)] if int(j) < len(names) else str(int(j))
                                    for j in chems))
        return (f"chemistry solve failed at step {step} (t = {float(state.time):g} .. "
                f"{float(state.time) + self.rd_dt:g}): {reason}; {what} in cells {cells_u}, "
                f"chemical {', '.join(repr(c) for c in chem_u)}. Try solver='kvaerno5' (stiff), a "
                f"larger max_steps (now {self.cfg.max_steps}) or a smaller rd_dt.")


__all__ = ["Chemistry", "ChemistryError", "ChemSolution", "SolverConfig", "integrate",
           "solve_chemistry", "rates", "make_context", "MaskedRMSNorm", "VectorField"]
