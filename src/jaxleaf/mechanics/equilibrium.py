"""The mechanical equilibrium of a tissue and its implicit gradients (issue #20).

A Metropolis-relaxed tissue (:func:`jaxleaf.relax`) sits near a minimum of VirtualLeaf's Hamiltonian
``H(x; theta)`` (:mod:`jaxleaf.mechanics.energy`, Merks et al. 2011 Eq. 1) but not at it: at ``T >
0`` it keeps thermal noise, and the relaxation stops on an energy-change threshold. This module
polishes it to the minimum ``x*(theta)`` with a deterministic Newton-CG solver and differentiates
``x*`` with respect to ``theta`` by the implicit function theorem,

    dx*/dtheta = -[d2H/dx2]^-1 d2H/dx dtheta,

with Hessian-vector products from JAX (``jax.jvp`` of ``jax.grad``) and conjugate gradients: no
Hessian is ever formed. ``theta`` is every mechanical parameter: the traced fields of
:class:`MechParams` (``lambda_area``, ``lambda_length`` (lambda_M), ``edge_rest_length`` (L_T),
``rel_perimeter_stiffness``) and the per-cell fields of the state that enter ``H``
(``target_area``, ``target_length``, ``lambda_length`` (the cell-length weights)); the cells'
``wall_stiffness`` enters ``H`` too but is held fixed (not in ``theta``).

Solver (:class:`EquilibriumSolver`): Newton steps ``p`` from truncated CG on the masked Hessian
(Eisenstat-Walker forcing ``|r| <= min(0.5, sqrt|g|) |g|``; on negative curvature CG stops and
the steepest-descent direction or its last iterate is used), then a backtracking line search that
accepts a trial point only if it is **admissible** (the Metropolis kernel's tests, applied to the
whole tissue at once: every cell's area positive, no element crossing another element of its own
cell, no outline element crossing another outline element; exactly collinear elements, which
yielding makes, are not crossings) and lowers the energy (Armijo), or,
once energy differences are round-off (``|dH| <= 64 eps |H|``), lowers the gradient norm. It stops
when the largest gradient component over the movable nodes is at most ``gtol`` (converged) or no
step can be accepted (stalled at round-off or at the admissibility boundary: ``converged`` false).

Gauge: with no fixed nodes ``H`` is invariant under translations and rotations of the whole
tissue, so its minimum is a 3-dimensional family. The result is put in a fixed gauge by aligning
it rigidly to the starting positions (least-squares Procrustes over the movable nodes; with one
fixed node, a rotation about it; with two or more, nothing to fix), and the linear solve adds the
projector onto the rigid modes to the Hessian so CG works on a definite operator. Functions of
shape (areas, lengths, aspect ratios) do not see the gauge at all.

Differentiation: :func:`jax.custom_jvp` whose tangent is a ``jax.lax.custom_linear_solve`` of
the Hessian system, so forward mode (``jax.jacfwd``, used by Levenberg-Marquardt) and reverse
mode (``jax.grad``: JAX transposes the linear solve) both work. The derivative with respect to
the starting positions is zero (the minimum does not move when the start does, within a basin).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..arrays import Array, Bool, Float, Int
from ..precision import require_x64
from ..tissue.packing import TissueState
from .energy import Hamiltonian, MechParams
from .geometry import cell_sums
from .metropolis import _orient

#: Per-cell state fields that enter H and are differentiated.
CELL_FIELDS = ("target_area", "target_length", "lambda_length")


class Options(NamedTuple):
    """Static solver options (see :class:`EquilibriumSolver`)."""

    gtol: float = 1e-9
    max_iter: int = 100
    max_backtracks: int = 40
    newton_cg_maxiter: int = 2000
    cg_rtol: float = 1e-11
    cg_maxiter: int = 20000
    check_simple: bool = True


class Equilibrium(NamedTuple):
    """A polished tissue. ``pos (N, 2)``: equilibrium positions (differentiable with respect to
    the parameters); ``energy_start``, ``energy``: ``H`` before and after; ``grad_norm``: the
    largest gradient component over movable nodes (energy per length); ``iterations``: Newton
    steps accepted; ``converged``: ``grad_norm <= gtol``; ``admissible``: the start passed the
    admissibility test (if not, nothing was moved)."""

    pos: Float[Array, "N 2"]
    energy_start: Float[Array, ""]
    energy: Float[Array, ""]
    grad_norm: Float[Array, ""]
    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    admissible: Bool[Array, ""]


class SimpleTables(eqx.Module):
    """Static element pairs for the whole-tissue admissibility test, built on the host.

    ``cell_pairs (P, 2)``: half-edge pairs of one cell sharing no node; ``outline_pairs (Q, 2)``:
    margin half-edge pairs sharing no node (both padded with the sentinel ``E``)."""

    cell_pairs: jnp.ndarray
    outline_pairs: jnp.ndarray


def simple_tables(state: TissueState) -> SimpleTables:
    """Build :class:`SimpleTables` from a concrete (not traced) state."""
    E = state.graph.he_node.shape[0]
    m = np.asarray(state.graph.he_mask)
    he = np.nonzero(m)[0]
    u = np.asarray(state.graph.he_node)
    v = np.asarray(state.graph.he_next)
    cell = np.asarray(state.graph.he_cell)

    def pairs(idx, group):
        o = np.argsort(group[idx], kind="stable")
        idx = idx[o]
        g = group[idx]
        starts = np.searchsorted(g, np.unique(g))
        ends = np.append(starts[1:], len(g))
        out = []
        for s, e in zip(starts, ends):
            k = idx[s:e]
            i, j = np.triu_indices(len(k), 1)
            a, b = k[i], k[j]
            keep = (u[a] != u[b]) & (u[a] != v[b]) & (v[a] != u[b]) & (v[a] != v[b])
            out.append(np.stack([a[keep], b[keep]], 1))
        out = np.concatenate(out) if out else np.zeros((0, 2), int)
        pad = max(8, 1 << max(len(out) - 1, 0).bit_length())  # power of two: few shapes compile
        full = np.full((pad, 2), E, np.int32)
        full[: len(out)] = out
        return full

    cp = pairs(he, cell)
    mh = np.asarray(state.graph.margin_hes)
    mh = mh[mh < E]
    op = pairs(mh, np.zeros(E, int))
    return SimpleTables(cell_pairs=jnp.asarray(cp), outline_pairs=jnp.asarray(op))


#: Orientations within this fraction of the segments' lengths count as collinear (not a crossing).
COLLINEAR_RTOL = 1e-9


def _crosses_strict(a, b, c, d):
    """Proper crossing of segments ab and cd, with nearly collinear points counted as on the
    line: yielding inserts nodes on straight walls, so a cell's elements can be exactly
    collinear, and there the plain sign test (the Metropolis kernel's, which only meets such a
    pair at a random proposal) reads round-off as a crossing."""
    o1, o2 = _orient(a, b, c), _orient(a, b, d)
    o3, o4 = _orient(c, d, a), _orient(c, d, b)
    lab = jnp.sqrt(jnp.sum((b - a) ** 2, -1))
    lcd = jnp.sqrt(jnp.sum((d - c) ** 2, -1))
    tol = COLLINEAR_RTOL * (lab + lcd)
    t1, t2 = tol * lab, tol * lcd
    return ((o1 * o2 < 0) & (jnp.abs(o1) > t1) & (jnp.abs(o2) > t1) &
            (o3 * o4 < 0) & (jnp.abs(o3) > t2) & (jnp.abs(o4) > t2))


def admissible(state: TissueState, tables: SimpleTables, pos, check_simple: bool = True):
    """The Metropolis kernel's admissibility tests on the whole tissue (scalar bool): every live
    cell's area is positive, and (``check_simple``) no element crosses a non-adjacent element of
    its own cell or, on the outline, another outline element."""
    a = cell_sums(state, pos).a
    ok = jnp.all(jnp.where(state.graph.cell_mask, a > 0, True))
    if not check_simple:
        return ok
    E = state.graph.he_node.shape[0]
    for pr in (tables.cell_pairs, tables.outline_pairs):
        valid = pr[:, 0] < E
        e1, e2 = jnp.minimum(pr[:, 0], E - 1), jnp.minimum(pr[:, 1], E - 1)
        hit = _crosses_strict(pos[state.graph.he_node[e1]], pos[state.graph.he_next[e1]],
                       pos[state.graph.he_node[e2]], pos[state.graph.he_next[e2]])
        ok = ok & ~jnp.any(hit & valid)
    return ok


# ---------------------------------------------------------------------- energy and gauge
def _with_theta(state: TissueState, theta) -> tuple[TissueState, MechParams]:
    params, cells = theta
    st = eqx.tree_at(lambda s: tuple(getattr(s.data, f) for f in CELL_FIELDS), state, tuple(cells))
    return st, params


def split_theta(state: TissueState, params: MechParams):
    """``theta = (params, (target_area, target_length, lambda_length))``: what is differentiated."""
    return params, tuple(getattr(state.data, f) for f in CELL_FIELDS)


def _movable(state: TissueState) -> jnp.ndarray:
    return (state.graph.node_mask & ~state.graph.node_fixed)[:, None]


def _energy(ham, state, theta, pos):
    st, params = _with_theta(state, theta)
    return ham.energy(st, params, pos)


def _grad(ham, state, theta, pos):
    """Gradient of ``H`` over movable nodes ``(N, 2)`` (zero elsewhere)."""
    return _value_and_grad(ham, state, theta, pos)[1]


def _value_and_grad(ham, state, theta, pos):
    """``H`` and its gradient over movable nodes (one program: smaller to compile)."""
    e, g = jax.value_and_grad(lambda x: _energy(ham, state, theta, x))(pos)
    return e, jnp.where(_movable(state), g, 0.0)


def _rigid_modes(state, pos, gauge: str):
    """Orthonormal rigid modes ``(K, N, 2)`` over the movable nodes (K = 3, 1 or 0)."""
    m = _movable(state)
    w = m[:, 0].astype(pos.dtype)
    if gauge == "none":
        return jnp.zeros((0,) + pos.shape, pos.dtype)
    if gauge == "rigid":
        c = jnp.sum(pos * w[:, None], 0) / jnp.maximum(jnp.sum(w), 1)
        vs = [jnp.where(m, jnp.array([1.0, 0.0], pos.dtype), 0.0),
              jnp.where(m, jnp.array([0.0, 1.0], pos.dtype), 0.0)]
    else:  # rotation about the fixed node
        fixed = state.graph.node_mask & state.graph.node_fixed
        c = pos[jnp.argmax(fixed)]
        vs = []
    d = pos - c
    vs.append(jnp.where(m, jnp.stack([-d[:, 1], d[:, 0]], -1), 0.0))
    out = []
    for v in vs:  # Gram-Schmidt
        for q in out:
            v = v - jnp.vdot(q, v) * q
        n = jnp.sqrt(jnp.vdot(v, v))
        out.append(v / jnp.where(n > 0, n, 1.0))
    return jnp.stack(out)


def _align(state, pos, ref, gauge: str):
    """``pos`` moved rigidly onto ``ref`` (least squares over movable nodes; see module doc)."""
    if gauge == "none":
        return pos
    m = _movable(state)
    w = m[:, 0].astype(pos.dtype)
    if gauge == "rigid":
        n = jnp.maximum(jnp.sum(w), 1)
        cp = jnp.sum(pos * w[:, None], 0) / n
        cr = jnp.sum(ref * w[:, None], 0) / n
    else:
        fixed = state.graph.node_mask & state.graph.node_fixed
        cp = cr = ref[jnp.argmax(fixed)]
    p, r = pos - cp, ref - cr
    cross = jnp.sum(w * (p[:, 0] * r[:, 1] - p[:, 1] * r[:, 0]))
    dot = jnp.sum(w * (p[:, 0] * r[:, 0] + p[:, 1] * r[:, 1]))
    phi = jnp.arctan2(cross, dot)
    c, s = jnp.cos(phi), jnp.sin(phi)
    rot = jnp.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], -1) + cr
    return jnp.where(m, rot, pos)


# ---------------------------------------------------------------------- Newton-CG polish
def _truncated_cg(A, b, tol, maxiter):
    """CG for ``A p = b`` from 0 stopping at ``|r| <= tol`` or on non-positive curvature (then
    the last iterate, or ``b`` itself on the first iteration: steepest descent)."""
    def cond(c):
        i, p, r, d, rr, done = c
        return (i < maxiter) & ~done

    def body(c):
        i, p, r, d, rr, done = c
        Ad = A(d)
        dAd = jnp.vdot(d, Ad)
        neg = dAd <= 0
        alpha = rr / jnp.where(neg, 1.0, dAd)
        p1 = p + alpha * d
        r1 = r - alpha * Ad
        rr1 = jnp.vdot(r1, r1)
        p_out = jnp.where(neg, jnp.where(i == 0, b, p), p1)
        d1 = r1 + (rr1 / jnp.where(rr > 0, rr, 1.0)) * d
        return i + 1, p_out, r1, d1, rr1, neg | (jnp.sqrt(rr1) <= tol)

    z = jnp.zeros_like(b)
    rr = jnp.vdot(b, b)
    _, p, *_ = jax.lax.while_loop(cond, body, (0, z, b, b, rr, jnp.sqrt(rr) <= tol))
    return p


def _polish(ham, opts: Options, gauge, tables, theta, state):
    """Raw Newton-CG polish of ``state.data.pos`` (not aligned). Returns ``(pos, stats (6,))`` with
    stats = energy_start, energy, grad_norm, iterations, converged, admissible (as floats)."""
    dt = state.data.pos.dtype
    eps = jnp.finfo(dt).eps
    m = _movable(state)

    def VG(x):
        return _value_and_grad(ham, state, theta, x)

    def G(x):
        return VG(x)[1]

    def gmax(g):
        return jnp.max(jnp.abs(g))

    x0 = state.data.pos
    ok0 = admissible(state, tables, x0, opts.check_simple)
    e0, g0 = VG(x0)

    def cond(c):
        x, e, g, k, stalled = c
        return (k < opts.max_iter) & ~stalled & (gmax(g) > opts.gtol) & ok0

    def body(c):
        x, e, g, k, stalled = c

        def A(v):
            v = jnp.where(m, v, 0.0)
            return jnp.where(m, jax.jvp(G, (x,), (v,))[1], 0.0)

        gn = jnp.sqrt(jnp.vdot(g, g))
        p = _truncated_cg(A, -g, jnp.minimum(0.5, jnp.sqrt(gn)) * gn, opts.newton_cg_maxiter)
        slope = jnp.vdot(g, p)
        p = jnp.where(slope < 0, p, -g)  # a direction that is not downhill: steepest descent
        slope = jnp.vdot(g, p)
        gnorm = gmax(g)

        def ls_cond(s):
            j, t, acc, *_ = s
            return (j < opts.max_backtracks) & ~acc

        def ls_body(s):
            j, t, acc, xb, eb, gb = s
            xt = x + t * p
            et, gt = VG(xt)
            fin = jnp.isfinite(et) & jnp.all(jnp.isfinite(gt))
            armijo = et <= e + 1e-4 * t * slope
            roundoff = (jnp.abs(et - e) <= 64 * eps * jnp.abs(e)) & (gmax(gt) < gnorm)
            good = fin & (armijo | roundoff) & admissible(state, tables, xt, opts.check_simple)
            return (j + 1, t * 0.5, good, jnp.where(good, xt, xb), jnp.where(good, et, eb),
                    jnp.where(good, gt, gb))

        _, _, acc, x1, e1, g1 = jax.lax.while_loop(
            ls_cond, ls_body, (0, jnp.ones((), dt), jnp.zeros((), bool), x, e, g))
        return x1, e1, g1, k + acc.astype(k.dtype), ~acc

    x, e, g, k, _ = jax.lax.while_loop(
        cond, body, (x0, e0, g0, jnp.zeros((), jnp.int32), jnp.zeros((), bool)))
    gn = gmax(g)
    stats = jnp.stack([e0, e, gn, k.astype(dt), (gn <= opts.gtol).astype(dt), ok0.astype(dt)])
    return x, stats


def _make_solve(ham, opts: Options, gauge: str):
    """The polish as a ``custom_jvp`` function ``(tables, theta, state) -> (pos, stats)`` whose
    tangent is the implicit-function solve (module docstring)."""

    @jax.custom_jvp
    def solve(tables, theta, state):
        return _polish(ham, opts, gauge, tables, theta, state)

    @solve.defjvp
    def solve_jvp(primals, tangents):
        tables, theta, state = primals
        _, dtheta, _ = tangents
        x, stats = solve(tables, theta, state)
        m = _movable(state)
        modes = _rigid_modes(state, x, gauge)

        def project(v):  # remove the rigid modes
            return v - jnp.einsum("k,kij->ij", jnp.einsum("kij,ij->k", modes, v), modes)

        # d/dtheta of the gradient at fixed x: the right-hand side of the implicit equation
        _, b = jax.jvp(lambda th: _grad(ham, state, th, x), (theta,), (dtheta,))
        b = project(jnp.where(m, b, 0.0))

        def matvec(v):
            hv = jax.jvp(lambda y: _grad(ham, state, theta, y), (x,), (jnp.where(m, v, 0.0),))[1]
            # definite operator: H on the movable complement of the rigid modes, the identity
            # on the rigid modes and on fixed / padded entries (their right-hand side is 0)
            return jnp.where(m, hv, v) + (v - project(v)) * jnp.where(m, 1.0, 0.0)

        def cg(mv, rhs):
            return jax.scipy.sparse.linalg.cg(mv, rhs, tol=opts.cg_rtol,
                                              maxiter=opts.cg_maxiter)[0]

        dx = jax.lax.custom_linear_solve(matvec, -b, cg, symmetric=True)
        return (x, stats), (project(jnp.where(m, dx, 0.0)), jnp.zeros_like(stats))

    return solve


_SOLVES: dict = {}


def _solve_fn(ham, opts, gauge):
    key = (ham, opts, gauge)
    if key not in _SOLVES:
        _SOLVES[key] = _make_solve(ham, opts, gauge)
    return _SOLVES[key]


def gauge_of(state: TissueState) -> str:
    """``"rigid"`` (no fixed node), ``"rotation"`` (one) or ``"none"`` (two or more) for a
    concrete state."""
    n = int(np.sum(np.asarray(state.graph.node_mask) & np.asarray(state.graph.node_fixed)))
    return "rigid" if n == 0 else "rotation" if n == 1 else "none"


class EquilibriumSolver(eqx.Module):
    """Polish states of one topology to the minimum of ``ham`` (module docstring).

    Build once per topology (the admissibility tables and the gauge come from a concrete state),
    then call it (jit-, vmap- and differentiation-friendly) on states of that topology:
    ``solver(state, params) -> Equilibrium``.
    """

    ham: Hamiltonian = eqx.field(static=True)
    opts: Options = eqx.field(static=True)
    gauge: str = eqx.field(static=True)
    tables: SimpleTables

    @classmethod
    def for_state(cls, state: TissueState, ham: Hamiltonian | None = None, **opts):
        # gtol 1e-9 and cg_rtol 1e-11 are below float32 round-off: no float32 equilibrium
        require_x64("jaxleaf.equilibrium (Newton-CG to gtol 1e-9)")
        ham = ham or Hamiltonian.from_names(["area", "wall_springs"])
        if not ham.exact_dH:
            # Newton on ``ham.energy`` would find the per-element energy's minimum, not a rest
            # state of the per-corner Metropolis dynamics: refuse rather than answer that
            raise ValueError("equilibrium minimises the energy; WallElements(rule="
                             "'virtualleaf_corner') has none (its corner dH is the change of no "
                             "energy): use rule 'per_element'")
        return cls(ham=ham, opts=Options(**opts), gauge=gauge_of(state),
                   tables=simple_tables(state))

    def __call__(self, state: TissueState, params: MechParams) -> Equilibrium:
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, state.data.pos.dtype), params)
        theta = split_theta(state, params)
        # the start enters only as a start: no gradient through it
        base = jax.tree_util.tree_map(jax.lax.stop_gradient, state)
        x, st = _solve_fn(self.ham, self.opts, self.gauge)(self.tables, theta, base)
        pos = _align(state, x, base.data.pos, self.gauge)
        return Equilibrium(pos=pos, energy_start=st[0], energy=st[1], grad_norm=st[2],
                           iterations=st[3].astype(jnp.int32), converged=st[4] > 0,
                           admissible=st[5] > 0)


@eqx.filter_jit
def _call(solver, state, params):
    return solver(state, params)


def equilibrium(state: TissueState, params: MechParams, ham: Hamiltonian | None = None,
                **opts) -> Equilibrium:
    """Polish a (Metropolis-relaxed) tissue to the energy minimum; see the module docstring.

    Args:
        state: padded tissue state (concrete: the admissibility tables are built from it); its
            ``target_area``, ``target_length``, ``lambda_length`` are differentiable.
        params: :class:`MechParams` (differentiable).
        ham: the enabled energy terms (default area + wall springs).
        **opts: :class:`Options` (``gtol`` on the largest gradient component, energy per length;
            ``max_iter`` Newton steps; ``cg_rtol``/``cg_maxiter`` of the implicit solve ...).
    Returns:
        :class:`Equilibrium`. For repeated calls on one topology (fits) build an
        :class:`EquilibriumSolver` once instead.
    """
    return _call(EquilibriumSolver.for_state(state, ham, **opts), state, params)


def max_downhill_move(state, params, ham, pos, key, sweeps: int = 20, stepsize=None):
    """Largest energy decrease found by ``sweeps`` T = 0 Metropolis sweeps from ``pos`` (a check
    that ``pos`` is a minimum: proposals of size ``stepsize`` find nothing downhill beyond
    round-off). Returns ``(total accepted dH over the sweeps (<= 0), accepted moves)``."""
    from .metropolis import relax

    p = eqx.tree_at(lambda q: (q.T,), params, (jnp.zeros(()),))
    if stepsize is not None:
        p = eqx.tree_at(lambda q: q.mc_stepsize, p, jnp.asarray(float(stepsize)))
    st = eqx.tree_at(lambda s: s.data.pos, state, pos)
    _, stats = relax(st, ham, p, key, sweeps, criterion="fixed")
    return float(stats.dH), int(stats.accepted)


__all__ = ["Equilibrium", "EquilibriumSolver", "Options", "equilibrium", "admissible",
           "simple_tables", "max_downhill_move"]
