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

This module is the growth-loop stage, :class:`Chemistry` (dilution, the per-step solve, failure
diagnosis); the vector field is :mod:`jaxleaf.chemistry.field`, the diffrax solve and the pure API
:mod:`jaxleaf.chemistry.ode`, the errors :mod:`jaxleaf.chemistry.errors`. Their names are
re-exported here, so ``from jaxleaf.chemistry.solver import integrate`` keeps working.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..models._base import AbstractModel, has_host_housekeeping
from ..tissue.packing import TissueState
from ..tissue.tissue import Tissue
from .errors import ChemistryError as ChemistryError
from .errors import _degenerate_geometry as _degenerate_geometry
from .field import Context as Context
from .field import VectorField as VectorField
from .field import _safe_inv as _safe_inv
from .field import geometry_ok as geometry_ok
from .field import make_context as make_context
from .ode import CONVENTIONS as CONVENTIONS
from .ode import SOLVERS as SOLVERS
from .ode import ChemSolution as ChemSolution
from .ode import MaskedRMSNorm as MaskedRMSNorm
from .ode import SolverConfig as SolverConfig
from .ode import _diffeqsolve as _diffeqsolve
from .ode import _integrate_jit as _integrate_jit
from .ode import _masks as _masks
from .ode import _rates_jit as _rates_jit
from .ode import canonical_model as canonical_model
from .ode import integrate as integrate
from .ode import make_solver as make_solver
from .ode import rates as rates
from .ode import solve_chemistry as solve_chemistry
from .ode import solve_raw as solve_raw


# ---------------------------------------------------------------------- the growth-loop stage
def _solve_step_impl(model, state, fields, ref_area, cfg, rd_dt, dt0):
    """One growth step's solve over ``rd_dt`` from ``state.time``, the concentrations first
    diluted by ``ref_area / area`` (physical convention); returns ``(ChemSolution, diluted chem
    (C, n_chem), areas (C,))``. Jitted as :func:`_solve_step`; kept unjitted here so a test can
    wrap it in ``eqx.debug.assert_max_traces`` to check that stepping does not retrace."""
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


_solve_step = eqx.filter_jit(_solve_step_impl)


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

    @property
    def after_housekeeping(self):
        """The model's host hook after housekeeping (a bound method), or None when the model
        has none (:func:`jaxleaf.models._base.has_host_housekeeping`): the Simulation then keeps
        its device-resident loop."""
        return self.model.after_housekeeping if has_host_housekeeping(self.model) else None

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
