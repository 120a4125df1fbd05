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
each cell's area when its concentrations were last set: the tissue's areas at
:meth:`Chemistry.bind` (the initial state, e.g. a LeafML file's geometry with its stored
concentrations), then the areas of each solve, split between daughters at divisions. So the
amounts ``sum(c * area)`` of the initial tissue are what the first solve starts from: the first
relaxation's area change is diluted like every later one. The reference is run state, not
chemistry state: it lives in the tissue (``Tissue.ref_area``) and in the packed data
(``Data.ref_area``); :func:`chemistry_stage` returns it updated, and the host topology update
(``Simulation.update_topology``) splits it at divisions
(:func:`jaxleaf.mechanics.topology.split_reference_areas`), as it remaps the wall-side amounts.

Geometry (areas, wall lengths) is taken from the relaxed state and held constant over a solve.
Solver: diffrax, Tsit5 (default) / Dopri5 / Dopri8 / Kvaerno5 (stiff) with a PID controller whose
error norm is the RMS over *live* entries only (padding would otherwise loosen the tolerance, see
shared/JAX-NOTES.md); padded entries have zero derivative. A failed solve (max steps, non-finite
values) raises :class:`ChemistryError` naming the step, the cells and the chemical; NaNs are never
repaired silently (a VirtualLeaf defect).

This module is the growth-loop stage: :func:`chemistry_stage`, the pure per-step solve with
dilution, and :class:`Chemistry`, its configuration and host side (checks, the model's per-cell
fields, failure diagnosis; it keeps no tissue); the vector field is
:mod:`jaxleaf.chemistry.field`, the diffrax solve and the pure API :mod:`jaxleaf.chemistry.ode`,
the errors :mod:`jaxleaf.chemistry.errors`. Their names are
re-exported here, so ``from jaxleaf.chemistry.solver import integrate`` keeps working.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..models._base import AbstractModel, has_host_housekeeping
from ..tissue.packing import Data, Graph, TissueState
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
def chemistry_stage(model, graph: Graph, data: Data, fields: dict, cfg: SolverConfig, rd_dt, dt0,
                    dilution: bool):
    """One growth step's reaction-transport solve, a pure function: ``(model, graph, data)`` (and
    the model's per-cell ``fields``, ``(C,)`` arrays by name) to new data.

    The concentrations are first diluted by ``data.ref_area / area`` (``dilution``, physical
    convention; zeros in ``ref_area`` leave a cell undiluted), then integrated over ``rd_dt``
    from ``data.time`` on the (relaxed, frozen) geometry of ``data.pos``.

    Returns ``(new_data, sol, chem0)``: the data with the solution's chemicals and wall-side
    values, ``time + rd_dt`` and (``dilution``) the areas of this solve as the next reference;
    the :class:`ChemSolution` (``ok`` says whether it can be used: a caller must check it) and
    the diluted starting chemicals ``(C, n_chem)`` (for a failure's diagnosis). Jitted as
    :func:`_solve_step`; kept unjitted so a test can wrap it in ``eqx.debug.assert_max_traces``
    to check that stepping does not retrace.
    """
    state = TissueState(graph, data)
    ctx = make_context(model, state, fields)
    chem = data.chem
    if cfg.convention == "physical":
        # Dilution by growth: carry amounts, not concentrations, through relaxation/divisions.
        ref_area = data.ref_area if dilution else jnp.zeros_like(data.ref_area)
        a = ctx.cell.area
        ok = (ref_area > 0) & (a > 0)
        ratio = jnp.where(ok, ref_area / jnp.where(ok, a, 1.0), 1.0)
        chem = jnp.where(ctx.cell.mask[:, None], chem * ratio[:, None], chem)
    t0 = data.time
    sol = _diffeqsolve(model, ctx, (chem, data.wall_chem), t0, t0 + rd_dt, cfg, dt0)
    # (areas of padding cells are 0 in ctx.cell.area, as pack pads ref_area)
    ref = ctx.cell.area.astype(data.ref_area.dtype) if dilution else data.ref_area
    new = eqx.tree_at(lambda d: (d.chem, d.wall_chem, d.time, d.ref_area), data,
                      (sol.chem, sol.wall_chem, data.time + rd_dt, ref))
    return new, sol, chem


_solve_step = eqx.filter_jit(chemistry_stage)


def cell_fields(model: AbstractModel, tissue: Tissue | None, C: int) -> dict:
    """The model's per-cell fields (``model.cell_fields``, ``Tissue.cell[name]``) padded to
    capacity ``C``: ``{name: (C,)}``; zeros for a field the tissue lacks."""
    out = {}
    for f in model.cell_fields:
        if tissue is None:
            raise ChemistryError(f"model {model.name!r} reads the per-cell field {f!r}: pass the "
                                 "tissue to Chemistry.solve (a Simulation does)")
        v = np.zeros(C)
        src = np.asarray(tissue.cell.get(f, np.zeros(tissue.n_cells)), float)
        v[: len(src)] = src
        out[f] = jnp.asarray(v)
    return out


def check_reference(ref_area, n_live: int, step: int) -> None:
    """Raise :class:`ChemistryError` when the dilution reference areas of the ``n_live`` live
    cells (``(C,)`` host array, :attr:`Data.ref_area`) are unset (NaN): no silent fallback to "no
    dilution", which would lose the amounts of the first relaxation."""
    if np.isnan(np.asarray(ref_area)[:n_live]).any():
        raise ChemistryError(f"chemistry solve at step {step}: no dilution reference areas; "
                             "call Chemistry.bind(tissue) (or initial_conditions) on the "
                             "initial tissue before packing it")


class Chemistry:
    """The chemistry stage of a :class:`jaxleaf.mechanics.simulate.Simulation`: configuration
    (model, solver options) and the host side of :func:`chemistry_stage` (checks, the model's
    per-cell fields, a failure's diagnosis). It keeps no tissue or run state: the dilution
    reference areas live in the tissue (:attr:`Tissue.ref_area`) and the packed
    :class:`jaxleaf.tissue.packing.Data`.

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
    its chemicals) before packing the tissue (before building the Simulation): it sets the
    tissue's dilution reference areas.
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
        """Take the tissue's cell areas as its dilution reference (:attr:`Tissue.ref_area`; with
        dilution only): the tissue's concentrations are read as amounts ``c * area`` at *this*
        geometry, so bind the tissue in the state its chemicals describe, before it is packed
        (a Simulation is then built on it, as :meth:`jaxleaf.Scene.simulation` does)."""
        if self.dilution:
            tissue.ref_area = np.asarray(tissue.areas(), float).copy()

    def initial_conditions(self, tissue: Tissue, seed: int = 0, **kw) -> Tissue:
        """``model.initial_conditions(tissue, seed, **kw)``, then :meth:`bind`."""
        self.model.initial_conditions(tissue, seed=seed, **kw)
        self.bind(tissue)
        return tissue

    def fields(self, tissue: Tissue | None, C: int) -> dict:
        """The model's per-cell fields from ``tissue``, padded to capacity ``C``
        (:func:`cell_fields`)."""
        return cell_fields(self.model, tissue, C)

    def on_divide(self, tissue: Tissue, divisions: list) -> None:
        """After host divisions (the dilution reference areas were split by
        :func:`jaxleaf.mechanics.topology.split_reference_areas`): let the model distribute
        chemicals/fields."""
        self.model.on_divide(tissue, divisions)

    # ------------------------------------------------------------------ device side
    def solve(self, state: TissueState, step: int, tissue: Tissue | None = None):
        """Integrate over ``rd_dt`` from ``state.data.time`` (:func:`chemistry_stage`); returns
        ``(state, info)``. ``tissue``: the host tissue the state was packed from, for the model's
        per-cell fields and the chemical names of a failure (needed only by a model with
        ``cell_fields``).

        Raises ChemistryError (naming step, cells, chemical) if the solve fails.
        """
        g, d = state.graph, state.data
        C = g.cell_mask.shape[0]
        n_live = int(np.sum(np.asarray(g.cell_mask)))
        if self.dilution:
            check_reference(d.ref_area, n_live, step)
        fields = self.fields(tissue, C)
        dt = d.pos.dtype
        new, sol, chem0 = _solve_step(canonical_model(self.model, dt), g, d, fields, self.cfg,
                                      jnp.asarray(self.rd_dt, dt),
                                      None if self.dt0 is None else jnp.asarray(self.dt0, dt),
                                      self.dilution)
        if not bool(sol.ok):
            state0 = eqx.tree_at(lambda s: s.data.chem, state, chem0)
            raise ChemistryError(self.diagnose(state0, fields, sol, step, tissue))
        return (TissueState(g, new),
                {"ode_steps": int(sol.num_steps), "ode_rejected": int(sol.num_rejected)})

    def diagnose(self, state: TissueState, fields: dict, sol, step: int,
                 tissue: Tissue | None = None) -> str:
        """The message of a failed solve: the step, the reason, the cells and chemicals (names
        from ``tissue`` if given, else the model's); ``state`` holds the diluted start."""
        names = (tissue.chem_names if tissue is not None
                 and len(tissue.chem_names) == state.data.chem.shape[1]
                 else self.model.cell_chemicals)
        n_live = int(np.sum(np.asarray(state.graph.cell_mask)))
        geo = _degenerate_geometry(state)
        if geo:
            return (f"chemistry solve failed at step {step} (t = {float(state.data.time):g}): "
                    f"{geo}; "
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
            c0 = np.asarray(state.data.chem[:n_live])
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
        return (f"chemistry solve failed at step {step} (t = {float(state.data.time):g} .. "
                f"{float(state.data.time) + self.rd_dt:g}): {reason}; {what} in cells {cells_u}, "
                f"chemical {', '.join(repr(c) for c in chem_u)}. Try solver='kvaerno5' (stiff), a "
                f"larger max_steps (now {self.cfg.max_steps}) or a smaller rd_dt.")


__all__ = ["Chemistry", "chemistry_stage", "cell_fields", "check_reference", "ChemistryError",
           "ChemSolution", "SolverConfig", "integrate",
           "solve_chemistry", "rates", "make_context", "MaskedRMSNorm", "VectorField"]
