"""Fitting mechanical parameters to observed cell shapes of a fixed topology (issue #20).

The forward model is the polished equilibrium of :mod:`jaxleaf.mechanics.equilibrium`: from the
tissue's positions (a snapshot or LeafML file: a Metropolis-relaxed tissue) the tissue is polished
to the minimum of VirtualLeaf's Hamiltonian at the trial parameters, and per-cell shape observables
(:mod:`jaxleaf.mechanics.shape`: area, perimeter, aspect ratio, cell length) are compared with the
data. Gradients and Jacobians come from the implicit adjoint (forward mode for Levenberg-Marquardt
and the uncertainty, reverse mode for BFGS and optax), so the fit uses the same solvers, convergence
test, standard errors and profiles as the chemistry fits (:mod:`jaxleaf.fitting`).

Data (:func:`read_shape_data`): a CSV with columns ``cell`` (or ``x, y``: matched to the nearest
cell centroid), ``observable`` (one of :data:`jaxleaf.mechanics.shape.CELL_OBSERVABLES`), ``value``
and optionally ``sigma`` (then residuals are divided by it and the summary reports chi-square;
observables of different units need it, or a relative loss: ``loss = "log_mse"``).

Fitted parameters: the scalar mechanical parameters of :class:`ShapeModel` (``lambda_length``
(lambda_M), ``rel_perimeter_stiffness``, ``edge_rest_length`` (L_T), ``lambda_area``); the others
are held at the scene's ``[mechanics]`` values and the tissue's per-cell fields.
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..mechanics.energy import Hamiltonian, MechParams
from ..mechanics.equilibrium import EquilibriumSolver
from ..mechanics.shape import CELL_OBSERVABLES, cell_observables
from ..tissue.packing import TissueState, pack
from ..tissue.tissue import Tissue
from .data import (
    _check_columns,
    build_targets,
    centroids,
    loss_weights,
    read_csv_columns,
    write_columns_csv,
)
from .errors import FitError
from .optimise import _fit_members, _one_dataset_members, run_options
from .params import param_specs
from .problem import LOSSES, Problem

SHAPE_COLUMNS = ("cell", "x", "y", "observable", "value", "sigma")
#: Fit precision of the polish: largest gradient component relative to the start's.
EQUILIBRIUM_RTOL = 1e-10


class ShapeModel(eqx.Module):
    """The fittable mechanical parameters (scalars; see :class:`MechParams` for units and
    VirtualLeaf names). ``cell_chemicals``: the observables predicted (the channels of the
    fit's targets)."""

    lambda_area: jnp.ndarray
    lambda_length: jnp.ndarray
    edge_rest_length: jnp.ndarray
    rel_perimeter_stiffness: jnp.ndarray
    cell_chemicals: tuple = eqx.field(static=True, default=("area",))
    name = "mechanics"
    quantity = "observable"

    @classmethod
    def param_names(cls) -> tuple:
        return ("lambda_area", "lambda_length", "edge_rest_length", "rel_perimeter_stiffness")

    @classmethod
    def from_params(cls, p: MechParams, observables) -> ShapeModel:
        return cls(**{k: jnp.asarray(getattr(p, k), float) for k in cls.param_names()},
                   cell_chemicals=tuple(observables))

    def params(self, base: MechParams) -> MechParams:
        names = self.param_names()
        return eqx.tree_at(lambda q: tuple(getattr(q, k) for k in names), base,
                           tuple(getattr(self, k) for k in names))


class ShapeSource(eqx.Module):
    """Forward model of a shape fit: ``predict(model) -> (pred (1, C, K), ok)``, the named
    observables at the equilibrium polished from ``state.data.pos`` (``ok``: the polish reached
    ``gtol`` on admissible cells and everything is finite)."""

    state: TissueState
    base: MechParams
    solver: EquilibriumSolver
    failure_message = ("the tissue does not polish to an energy minimum at the starting "
                       "parameters (gradient above the tolerance, or a cell would stop being "
                       "simple): try other start values or a relaxed tissue")

    def predict(self, model: ShapeModel, cfg=None, adjoint=None):
        eq = self.solver(self.state, model.params(self.base))
        pred = cell_observables(self.state, eq.pos, model.cell_chemicals)[None]
        ok = eq.converged & eq.admissible & jnp.all(jnp.isfinite(pred))
        return pred, ok


def read_shape_data(source) -> dict:
    """Shape observations as columns (see the module docstring); a CSV path or a dict of
    columns. Returns the columns in :func:`jaxleaf.fitting.data.read_data`'s layout (``time`` 0, the
    observable in ``chemical``). Raises :class:`FitError` naming the file and row."""
    if isinstance(source, dict):
        cols, p = {k: np.asarray(v) for k, v in source.items()}, "<data>"
    else:
        p = Path(source)
        if not p.is_file():
            raise FitError(f"no such data file: {p}", "data.file")
        cols = read_csv_columns(p, SHAPE_COLUMNS, "observable", "cell, observable, value")
    for need in ("observable", "value"):
        if need not in cols:
            raise FitError(f"{p}: missing column {need!r} (need cell or x/y, observable, value)",
                           "data.file")
    obs = np.asarray(cols.pop("observable"), object)
    for i, o in enumerate(obs):
        if o not in CELL_OBSERVABLES:
            raise FitError(f"{p}: row {i + 1}: unknown observable {o!r}; allowed: "
                           f"{', '.join(CELL_OBSERVABLES)}", "data.file")
    out = {k: np.asarray(v, float) for k, v in cols.items()}
    out.update(time=np.zeros(len(obs)), chemical=obs)
    return _check_columns(out, p)


def observables_of(cols: dict) -> tuple:
    """The observables present in the data, in :data:`CELL_OBSERVABLES` order."""
    have = set(np.asarray(cols["chemical"], object)[np.isfinite(cols["value"])].tolist())
    return tuple(k for k in CELL_OBSERVABLES if k in have)


def shape_setup(tissue, data, params, bounds=None, *, mech: MechParams | None = None,
                ham: Hamiltonian | None = None, loss: str = "mse", gtol: float | None = None):
    """Validate and build ``(problem, targets)`` of a shape fit.

    Args:
        tissue: the host :class:`Tissue` (fixed topology; its positions are the start of every
            polish, its per-cell fields are held).
        data: path or columns (:func:`read_shape_data`).
        params, bounds: as :func:`jaxleaf.fit` (names from :meth:`ShapeModel.param_names`).
        mech: the other mechanical parameters and the starting values (default MechParams()).
        ham: the energy terms (default area + wall springs).
        gtol: the polish's gradient tolerance (default ``EQUILIBRIUM_RTOL`` x the start's
            largest gradient component).
    """
    from ..chemistry.solver import SolverConfig
    if not isinstance(tissue, Tissue):
        raise FitError(f"expected a Tissue, got {type(tissue).__name__}", "tissue")
    if loss not in LOSSES:
        raise FitError(f"unknown loss {loss!r}; allowed: {', '.join(LOSSES)}", "fit.loss")
    names = [params] if isinstance(params, str) else list(params)
    allowed = ShapeModel.param_names()
    for n in names:
        if n not in allowed:
            raise FitError(f"unknown parameter {n!r} for a shape fit; allowed: "
                           f"{', '.join(allowed)}", "fit.params")
    mech = mech or MechParams()
    ham = ham or Hamiltonian.from_names(["area", "wall_springs"])
    cols = read_shape_data(data)
    observables = observables_of(cols)
    state = pack(tissue, headroom=1.0)
    C = state.graph.cell_mask.shape[0]
    tg = build_targets(cols, observables, np.zeros(1), [tissue.n_cells], C,
                       lambda k: centroids(tissue))
    if gtol is None:
        from ..mechanics.equilibrium import _grad, split_theta

        g0 = float(jnp.max(jnp.abs(_grad(ham, state, split_theta(state, mech), state.data.pos))))
        gtol = EQUILIBRIUM_RTOL * max(g0, 1.0)
    solver = EquilibriumSolver.for_state(state, ham, gtol=float(gtol))
    model = ShapeModel.from_params(mech, observables)
    specs = param_specs(model, names, bounds)
    source = ShapeSource(state=state, base=mech, solver=solver)
    problem = Problem(model=model, source=source, specs=specs, cfg=SolverConfig(), loss=loss)
    return problem, loss_weights(tg, loss)


def fit_shape(tissue, data, params, bounds=None, *, mech=None, ham=None, loss="mse",
              start=None, starts=None, n_starts: int = 1, spread: float = 5.0, seed: int = 0,
              equilibrium_gtol=None, **kw) -> list:
    """Fit mechanical ``params`` to shape ``data`` (module docstring); keyword arguments as
    :func:`jaxleaf.fit` (solver, steps, gtol/xtol, uncertainty, profile, progress ...). Returns
    one :class:`jaxleaf.FitResult` per start (``n_starts`` log-uniform within ``spread``, the
    first at ``start`` or the ``mech`` values)."""
    import time

    t0 = time.perf_counter()
    run = run_options(dict(kw), "fit_shape")
    problem, tg = shape_setup(tissue, data, params, bounds, mech=mech, ham=ham, loss=loss,
                              gtol=equilibrium_gtol)
    u0, thetas, tgs, dev = _one_dataset_members(problem, tg, start, starts, n_starts, spread,
                                                seed)
    return _fit_members(problem, tgs, dev, False, u0, thetas, t_start=t0, **run)


def synthetic_shape_columns(tissue, truth: MechParams, observables, *, ham=None, noise=0.0,
                            seed=0, sigma=False, cells=None) -> dict:
    """Observations of a tissue polished at the ``truth`` parameters, with relative Gaussian
    ``noise`` (``sigma``: a sigma column of ``noise x`` the true value) for ``cells`` (default
    all). Returns columns for :func:`write_shape_csv`."""
    ham = ham or Hamiltonian.from_names(["area", "wall_springs"])
    for o in observables:
        if o not in CELL_OBSERVABLES:
            raise FitError(f"unknown observable {o!r}; allowed: {', '.join(CELL_OBSERVABLES)}",
                           "synthetic.observables")
    state = pack(tissue, headroom=1.0)
    eq = eqx.filter_jit(EquilibriumSolver.for_state(state, ham, gtol=1e-9))(state, truth)
    if not bool(eq.converged):
        raise FitError(f"the tissue does not polish to a minimum at the true parameters "
                       f"(gradient {float(eq.grad_norm):.3g})", "synthetic.truth")
    vals = np.asarray(cell_observables(state, eq.pos, tuple(observables)))[: tissue.n_cells]
    cells = np.arange(tissue.n_cells) if cells is None else np.asarray(cells, int)
    rng = np.random.default_rng(seed)
    cell_col, obs_col, val_col, sig_col = [], [], [], []
    for k, o in enumerate(observables):
        v = vals[cells, k]
        cell_col.append(cells)
        obs_col += [o] * len(cells)
        val_col.append(v * (1 + noise * rng.standard_normal(len(cells))))
        sig_col.append(noise * np.abs(v))
    out = {"cell": np.concatenate(cell_col), "observable": np.asarray(obs_col, object),
           "value": np.concatenate(val_col)}
    if sigma:
        out["sigma"] = np.concatenate(sig_col)
    return out


def write_shape_csv(cols: dict, path) -> Path:
    """Write shape observation columns as CSV (atomically: a temporary file renamed over it)."""
    keys = [k for k in ("cell", "x", "y", "observable", "value", "sigma") if k in cols]
    return write_columns_csv(cols, path, keys, "observable")
