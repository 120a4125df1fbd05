"""Solvers for :func:`jaxleaf.fit`: Levenberg-Marquardt on the Gauss-Newton system, BFGS
(optimistix) and, for the optax first-order loop (:mod:`jaxleaf.fitting.optax_loop`), one
convergence test for all of them.

Convergence (:class:`Convergence`) means the two conditions of a smooth local minimum, both
measured in the transformed space ``u`` (log rates: a change of 1e-6 in ``u`` is a relative change
of 1e-6 in the rate; bounded parameters: the sigmoid's argument):

- **gradient**: the largest scaled gradient ``|g_i| / H_ii`` (``g`` the gradient of the loss,
  ``H`` its Gauss-Newton curvature ``J^T J`` up to the loss's constant; for the Huber loss the
  curvature of its quadratic part) is at most ``gtol``. It is the distance to the minimum along
  each coordinate that a Newton step would predict, so it vanishes at a noisy optimum and at an
  exact fit alike, whatever the loss's units. A parameter the data do not touch (``H_ii = 0``,
  ``g_i = 0``) counts as 0. The gradient is projected: a bounded parameter whose sigmoid is
  saturated (within ``BOUND_EPS`` of a bound) with the gradient pushing it outwards is at an
  active bound; its component is dropped from the test and LM holds it there.
- **step**: the last accepted step (or, when no step is accepted any more, the step the solver
  proposes) is at most ``xtol`` in every coordinate.

``stopped`` is ``"converged"`` when both hold, ``"max_steps"`` when the step budget ran out first,
``"stalled"`` when the solver can make no more progress without meeting them (Levenberg-Marquardt's
damping exhausted, BFGS's line search stuck, or Adam's loss flat over ``patience`` steps),
``"interrupted"`` on Ctrl-C (the last accepted point is kept). A fit is ``ok`` only when
converged.

Levenberg-Marquardt (:func:`lm`): each iteration evaluates the residuals and their Jacobian at one
trial point (forward mode through the diffrax solve, ``jax.jacfwd``: ``P`` tangents ride along one
solve), solves ``(J^T J + lambda D) delta = -J^T r`` with Moré's scaling ``D`` (the largest
``diag(J^T J)`` seen), accepts on the gain ratio and updates ``lambda`` as Nielsen (1999). The
evaluation is ``jax.vmap`` ped over members (multi-start, several data sets, profile points);
the damping logic runs on the host (``P`` is small), so every iteration is one compiled call.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

GTOL = 1e-6
XTOL = 1e-6
MAX_U_STEP = 2.0  # largest LM step in u per iteration (a factor e^2 in a log-rate)
BOUND_EPS = 1e-7  # sigmoid within this of 0 or 1: at the bound


@dataclasses.dataclass
class Convergence:
    """The convergence test of one fit member (see the module docstring).

    ``grad``: largest scaled gradient ``|g_i| / H_ii`` at the result; ``step``: the step it was
    judged on; ``gtol``, ``xtol``: the thresholds; ``stopped``: "converged" | "max_steps" |
    "stalled"; ``iterations``: solver iterations (evaluations of the residuals for LM);
    ``solver``: "lm" | "bfgs" | the optax optimiser's name."""

    grad: float
    step: float
    gtol: float
    xtol: float
    stopped: str
    iterations: int
    solver: str
    at_bound: tuple = ()

    @property
    def converged(self) -> bool:
        return self.stopped == "converged"

    def describe(self) -> str:
        return (f"scaled gradient {self.grad:.2g} (tol {self.gtol:g}), last step {self.step:.2g} "
                f"(tol {self.xtol:g}) in the fitted (log) space")


def at_bound(specs, u, g) -> np.ndarray:
    """``(S, P)`` bool: bounded parameters at an active bound (sigmoid saturated, gradient of
    the loss pointing outwards, so descent would push them further)."""
    u, g = np.atleast_2d(np.asarray(u, float)), np.atleast_2d(np.asarray(g, float))
    out = np.zeros(u.shape, bool)
    for i, s in enumerate(specs):
        if s.transform in ("sigmoid", "log_sigmoid"):
            with np.errstate(over="ignore"):
                f = 1.0 / (1.0 + np.exp(-u[:, i]))
            out[:, i] = ((f < BOUND_EPS) & (g[:, i] > 0)) | ((f > 1 - BOUND_EPS) & (g[:, i] < 0))
    return out


# ---------------------------------------------------------------------- Gauss-Newton evaluation
def _gn_one(u, targets, problem):
    """SSR, ``J^T r (P,)``, ``J^T J (P, P)``, ok and the predictions ``(T, C, n)`` at one
    ``u``."""
    fwd = dataclasses.replace(problem, adjoint="forward")

    def res(v):
        pred, ok = fwd.predict(v)
        r = fwd.residuals_of(pred, targets).reshape(-1)
        return r, (r, ok, pred)

    J, (r, ok, pred) = jax.jacfwd(res, has_aux=True)(u)
    if problem.loss == "huber":
        # Gradient and curvature of the Huber loss (x n_obs): psi(r) and the quadratic part.
        d = problem.huber_delta
        psi = jnp.clip(r, -d, d)
        quad = (jnp.abs(r) <= d).astype(r.dtype)
        ssr = jnp.sum(jnp.where(jnp.abs(r) <= d, 0.5 * r * r, d * (jnp.abs(r) - 0.5 * d))) * 2
        g = J.T @ psi
        H = (J * quad[:, None]).T @ J
    else:
        ssr = r @ r
        g = J.T @ r
        H = J.T @ J
    ok = ok & jnp.isfinite(ssr) & jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(g))
    return ssr, g, H, ok, pred


@eqx.filter_jit
def gn_eval(u, targets, problem, batched: bool):
    """:func:`_gn_one` ``vmap`` ped over members ``u (S, P)`` (targets batched or shared)."""
    ax = 0 if batched else None
    return jax.vmap(lambda uu, tt: _gn_one(uu, tt, problem), in_axes=(0, ax))(u, targets)


def scaled_gradient(g, H) -> np.ndarray:
    """``max_i |g_i| / H_ii`` per member (``g (S, P)``, ``H (S, P, P)``)."""
    g = np.asarray(g, float)
    d = np.diagonal(np.asarray(H, float), axis1=-2, axis2=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d > 0, np.abs(g) / np.where(d > 0, d, 1.0), np.where(g == 0, 0.0, np.inf))
    return s.max(axis=-1)


# ---------------------------------------------------------------------- Levenberg-Marquardt
@dataclasses.dataclass
class LMResult:
    u: np.ndarray  # (S, P)
    ssr: np.ndarray  # (S,)
    g: np.ndarray  # (S, P)
    H: np.ndarray  # (S, P, P)
    ok: np.ndarray  # (S,)
    pred: np.ndarray  # (S, T, C, n)
    history: np.ndarray  # (iterations + 1, S) SSR after each iteration (accepted point)
    conv: list  # Convergence per member


def lm(problem, u0, targets, batched: bool, steps: int, *, gtol: float = GTOL,
       xtol: float = XTOL, fixed=None, bar=None, on_start_failure=None) -> LMResult:
    """Levenberg-Marquardt from ``u0 (S, P)`` for at most ``steps`` iterations (see the module
    docstring). ``fixed (S, P)`` bool: coordinates held at their start (profiles). ``bar``: a
    progress bar with ``update(k, loss, best)``; ``on_start_failure(ok (S,))``: called when
    some starts fail to solve (it may raise)."""
    u = np.array(u0, float)
    S, P = u.shape
    fixed = np.zeros((S, P), bool) if fixed is None else np.asarray(fixed, bool)
    free = ~fixed
    ssr, g, H, ok, pred = (np.array(x) for x in gn_eval(jnp.asarray(u), targets, problem,
                                                        batched))
    if not ok.all() and on_start_failure is not None:
        on_start_failure(ok)
    g = np.where(free, g, 0.0)
    dscale = np.maximum(np.diagonal(H, axis1=1, axis2=2).copy(), 0.0)
    dmax = dscale.max(axis=1, keepdims=True)
    lam = np.full(S, 1e-3)  # relative to the Moré scaling
    nu = np.full(S, 2.0)
    done = ~ok.copy()
    stopped = np.where(ok, "max_steps", "stalled").astype(object)
    last_step = np.full(S, np.inf)
    judged = np.full(S, np.inf)
    iters = np.zeros(S, int)
    hist = [np.where(ok, ssr, np.nan)]
    eye = np.eye(P)
    specs = problem.specs
    try:  # Ctrl-C: stop with the last accepted point of every member ("interrupted")
        for k in range(1, int(steps) + 1):
            if done.all():
                break
            # the damped system on the free coordinates (fixed ones and those at an active bound:
            # identity rows, zero gradient)
            free = ~fixed & ~at_bound(specs, u, g)
            dsc = np.maximum(dscale, 1e-12 * np.maximum(dmax, 1e-300))
            A = H + lam[:, None, None] * (dsc[:, :, None] * eye)
            A = np.where(free[:, :, None] & free[:, None, :], A, eye)
            rhs = np.where(free, -g, 0.0)
            try:
                delta = np.linalg.solve(A, rhs[..., None])[..., 0]
            except np.linalg.LinAlgError:
                delta = np.stack([np.linalg.lstsq(A[i], rhs[i], rcond=None)[0] for i in range(S)])
            big = np.abs(delta).max(axis=1)
            delta *= np.where(big > MAX_U_STEP, MAX_U_STEP / np.maximum(big, 1e-300), 1.0)[:, None]
            delta = np.where(done[:, None], 0.0, delta)
            step_size = np.abs(delta).max(axis=1)
            gain = -(np.einsum("sp,sp->s", delta, g) +
                     0.5 * np.einsum("sp,spq,sq->s", delta, H, delta))  # of SSR / 2
            u_try = u + delta
            ssr_t, g_t, H_t, ok_t, pred_t = (np.array(x) for x in gn_eval(
                jnp.asarray(u_try), targets, problem, batched))
            g_t = np.where(fixed, 0.0, g_t)
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.where(gain > 0, 0.5 * (ssr - ssr_t) / gain, -np.inf)
            accept = ~done & ok_t & np.isfinite(ssr_t) & (rho > 1e-4)
            iters += ~done
            a = accept
            u[a], ssr[a], g[a], H[a], pred[a] = u_try[a], ssr_t[a], g_t[a], H_t[a], pred_t[a]
            last_step[a] = step_size[a]
            dscale = np.maximum(dscale, np.diagonal(H, axis1=1, axis2=2))
            dmax = dscale.max(axis=1, keepdims=True)
            lam = np.where(a, lam * np.maximum(1 / 3, 1 - (2 * np.clip(rho, 0, 1) - 1) ** 3),
                           np.where(done, lam, lam * nu))
            nu = np.where(a, 2.0, np.where(done, nu, nu * 2))
            # convergence: scaled gradient at the current point and the step (the accepted one, or
            # the one just proposed and refused: near the optimum the solver's noise refuses it)
            free = ~fixed & ~at_bound(specs, u, g)
            sg = scaled_gradient(np.where(free, g, 0.0), np.where(free[:, :, None], H, 0.0))
            step_now = np.where(a, step_size, np.minimum(last_step, step_size))
            conv = ~done & (sg <= gtol) & (step_now <= xtol)
            judged = np.where(~done, step_now, judged)
            stopped[conv] = "converged"
            done |= conv
            stall = ~done & ((nu > 2.0 ** 40) | (lam > 1e16))
            stopped[stall] = "stalled"
            done |= stall
            hist.append(np.where(ok, ssr, np.nan))
            if bar is not None:
                best = np.nanmin(hist[-1]) if np.isfinite(hist[-1]).any() else math.nan
                bar.update(k, float(hist[-1][0]), float(best))
    except KeyboardInterrupt:
        stopped[~done] = "interrupted"
        done[:] = True
    bound = at_bound(specs, u, g) & ~fixed
    free = ~fixed & ~bound
    sg = scaled_gradient(np.where(free, g, 0.0), np.where(free[:, :, None], H, 0.0))
    judged = np.where(np.isfinite(judged), judged, last_step)
    conv = [Convergence(grad=float(sg[i]), step=float(judged[i]), gtol=gtol, xtol=xtol,
                        stopped=str(stopped[i]), iterations=int(iters[i]), solver="lm",
                        at_bound=tuple(sp.name for j, sp in enumerate(specs) if bound[i, j]))
            for i in range(S)]
    return LMResult(u=u, ssr=ssr, g=g, H=H, ok=ok, pred=pred, history=np.asarray(hist),
                    conv=conv)


# ---------------------------------------------------------------------- BFGS (optimistix)
def _loss_with_jvp(problem, targets):
    """The loss of ``u`` with a JVP rule built from its reverse-mode gradient: optimistix
    linearises the objective, and diffrax's checkpointed adjoint has no forward mode."""

    @jax.custom_jvp
    def f(u):
        return problem.value(u, targets)

    @f.defjvp
    def f_jvp(primals, tangents):
        (u,), (t,) = primals, tangents
        val, g = jax.value_and_grad(problem.value)(u, targets)
        return val, jnp.vdot(g, t)

    return f


def _bfgs_solver(rtol):
    import optimistix as optx

    return optx.BFGS(rtol=rtol, atol=rtol)


@eqx.filter_jit
def _bfgs_init(u, targets, problem, batched, rtol):
    solver = _bfgs_solver(rtol)
    ax = 0 if batched else None

    def one(uu, tt):
        fn = _loss_with_jvp(problem, tt)
        f_struct = jax.ShapeDtypeStruct((), uu.dtype)
        return solver.init(lambda y, a: (fn(y), None), uu, None, {}, f_struct, None,
                           frozenset())

    return jax.vmap(one, in_axes=(0, ax))(u, targets)


@eqx.filter_jit
def _bfgs_step(u, state, done, targets, problem, batched, rtol):
    """One BFGS step of every member; members that are ``done (S,)`` keep ``u`` and state."""
    import optimistix as optx

    solver = _bfgs_solver(rtol)
    ax = 0 if batched else None

    def one(uu, ss, dd, tt):
        fn = _loss_with_jvp(problem, tt)
        y, new, _ = solver.step(lambda y, a: (fn(y), None), uu, None, {}, ss, frozenset())
        term, result = solver.terminate(lambda y, a: (fn(y), None), y, None, {}, new,
                                        frozenset())
        y = jnp.where(dd, uu, y)
        new = jax.tree.map(lambda a, b: jnp.where(dd, a, b) if eqx.is_array(a) else b, ss, new)
        # optimistix's public comparison (an ``EnumerationItem`` compares to a ``RESULTS``
        # member as a bool array), not its private ``_value`` code
        return y, new, new.f_info.f, term, result != optx.RESULTS.successful

    return jax.vmap(one, in_axes=(0, 0, 0, ax))(u, state, done, targets)


def bfgs(problem, u0, targets, batched: bool, steps: int, *, gtol: float = GTOL,
         xtol: float = XTOL, bar=None, rtol: float = 1e-12):
    """BFGS (``optimistix.BFGS``, backtracking Armijo line search) from ``u0 (S, P)``, stepped
    from the host so the convergence test and the progress bar see every step. Returns
    ``(u (S, P), history (k, S) loss at the accepted point, Convergence list)``; a member
    stops when its accepted step is below ``xtol`` (then the caller does the gradient half of
    the test at the result: it needs the Jacobian), when optimistix reports a failure, or after
    50 steps without an accepted move ("stalled")."""
    u = jnp.asarray(u0, float)
    S = u.shape[0]
    state = _bfgs_init(u, targets, problem, batched, rtol)
    done = np.zeros(S, bool)
    stopped = np.full(S, "max_steps", object)
    last_step = np.full(S, np.inf)
    iters = np.zeros(S, int)
    best_u = np.asarray(u0, float).copy()
    hist = []
    prev = np.asarray(u0, float)
    stuck = np.zeros(S, int)
    try:  # Ctrl-C: stop with the last accepted point ("interrupted")
        for k in range(1, int(steps) + 1):
            y, state, f, term, failed = _bfgs_step(u, state, jnp.asarray(done), targets, problem,
                                                   batched, rtol)
            y_np, f_np = np.asarray(y, float), np.asarray(f, float)
            moved = np.abs(y_np - prev).max(axis=1)
            iters += ~done
            act = ~done
            last_step = np.where(act & (moved > 0), moved, last_step)
            stuck = np.where(act & (moved == 0), stuck + 1, 0)
            best_u[act] = y_np[act]
            hist.append(np.where(done, hist[-1], f_np) if hist else f_np)
            u = y
            prev = np.where(done[:, None], prev, y_np)
            small = act & (last_step <= xtol)
            stopped[small] = "converged"  # provisional: the gradient test decides (caller)
            done |= small
            bad = act & ~small & (np.asarray(failed) | (stuck > 50))
            stopped[bad] = "stalled"
            done |= bad
            if bar is not None:
                bar.update(k, float(hist[-1][0]), float(np.nanmin(hist[-1])))
            if done.all():
                break
    except KeyboardInterrupt:
        stopped[~done] = "interrupted"
        if not hist:
            raise
    conv = [Convergence(grad=math.nan, step=float(last_step[i]), gtol=gtol, xtol=xtol,
                        stopped=str(stopped[i]), iterations=int(iters[i]), solver="bfgs")
            for i in range(S)]
    return best_u, np.asarray(hist).reshape(-1, S), conv
