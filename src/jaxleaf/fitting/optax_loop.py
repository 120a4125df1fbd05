"""The optax solvers of a fit: the optimiser factory (:func:`make_optimizer`: learning-rate
schedules, gradient clipping, updates from failed solves skipped) and the vmapped first-order
loop (:func:`_optimise`) with its stopping rules.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .errors import FitError
from .problem import _start_failed

SCHEDULES = ("constant", "warmup_cosine", "cosine", "exponential")
OPTAX_OPTIMIZERS = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd,
                    "rmsprop": optax.rmsprop, "adabelief": optax.adabelief}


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
