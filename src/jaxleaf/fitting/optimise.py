"""Fitting model rates to measured concentrations, differentiating through the diffrax solve:
:func:`fit` and :func:`fit_batch` (multi-start, several data sets).

A biologist has concentrations (or reporter intensities) in the cells of a tissue at a few times
and wants the model rates that explain them. :func:`fit` minimises a loss between the model's
predicted concentrations (:mod:`jaxleaf.fitting.forward`) and the data over named model
parameters, differentiating through the reaction-transport solve of :mod:`jaxleaf.chemistry.solver`.
Solvers (:mod:`jaxleaf.fitting.solve`): Levenberg-Marquardt on forward-mode Jacobians (the default
for least-squares losses with few parameters), BFGS from optimistix (other losses; reverse-mode
gradients, diffrax ``RecursiveCheckpointAdjoint`` by default, ``DirectAdjoint`` on request), or an
optax optimiser (:mod:`jaxleaf.fitting.optax_loop`: Adam ..., learning-rate schedule, gradient
clipping). Every fit ends with one convergence test (scaled gradient and step,
:class:`jaxleaf.fitting.solve.Convergence`): ``stopped`` is "converged", "max_steps" or
"stalled", and ``ok`` is true only when converged. Standard errors:
:mod:`jaxleaf.fitting.uncertainty`; profile-likelihood intervals: :mod:`jaxleaf.fitting.profile`.

A failed solve during the fit (max steps, non-finite values) gives a NaN loss: Levenberg-Marquardt
refuses that trial step (and raises its damping), BFGS's line search backtracks, and optax
updates are skipped (``optax.apply_if_finite``, counted in ``FitResult.skipped``), instead of
stepping on a made-up residual.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable

import diffrax
import jax.numpy as jnp
import numpy as np
import optax

from ..chemistry.solver import Chemistry
from ..models._base import AbstractModel
from .data import _device_targets, build_targets, centroids, loss_weights, read_data
from .errors import FitError
from .forward import GrowthHistory
from .optax_loop import OPTAX_OPTIMIZERS, _lr_values, _optimise, make_optimizer
from .params import _starts, _theta, get_values, set_values
from .problem import _loss_from_ssr, _start_failed, setup
from .profile import profile as _profile
from .report import FitResult, _Bar, best_of
from .solve import GTOL, XTOL, Convergence, at_bound, bfgs, gn_eval, lm, scaled_gradient
from .uncertainty import _gauss_newton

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
        gtol, xtol: the convergence test (:class:`jaxleaf.fitting.solve.Convergence`): scaled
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
        profile: names of fitted parameters to profile (:func:`jaxleaf.fitting.profile.profile`,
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
    :func:`fit_batch` shared with other problems, e.g. :func:`jaxleaf.fitting.shape.fit_shape`)."""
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


def _run(problem, tgs, dev, batched, u0, thetas, *, optimizer, steps, gtol, xtol, opt_args,
         clip, tol, patience, loss_tol, with_uncertainty, progress, stream, t_start, label):
    """Fit members ``u0 (S, P)`` with the resolved solver, test convergence at each result and
    build one :class:`FitResult` per member."""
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
