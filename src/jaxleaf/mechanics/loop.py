"""The device-resident growth loop: many growth steps in one jitted program.

VirtualLeaf's main loop (``VirtualLeaf.cpp``, ``TimeStep``) is, per call: one Monte Carlo sweep
(``DisplaceNodes``), node insertion (``InsertNodes``, i.e. yielding), and, once the sweep's energy
change is above ``-energy_threshold`` (relaxed), housekeeping (growth and division,
``DoCellHouseKeeping``) and the reaction-diffusion step. :func:`grow_loop` runs that order on the
device: sweep after sweep, with the yield test after *every* sweep, and at the end of each growth
step (relaxed, or ``max_sweeps`` reached) the relaxed energy, the finiteness check and the
housekeeping rule. It returns to the host only when the host must act:

- ``YIELD``: an element (neither of whose nodes is fixed) is longer than the yielding threshold
  after a sweep; the host inserts the midpoints and calls again. If that sweep had also ended the
  step, ``pending`` says so and the next call starts with the step's end (as VirtualLeaf, which
  yields and then does housekeeping in the same ``TimeStep``). The step's sweep count carries
  over (``partial``), so ``max_sweeps`` and the per-step records are per growth step;
- ``DIVIDE``: the housekeeping rule flagged cells to divide (the host divides them);
- ``NONFINITE``: positions or energy of a relaxed tissue are not finite (the host raises);
- ``DONE``: ``max_steps`` growth steps were completed.

Randomness is that of :func:`jaxleaf.mechanics.metropolis.relax`: sweep ``s`` of growth step ``k``
uses ``fold_in(fold_in(key, k), s)``, so a trajectory does not depend on how it is cut into calls
(frames, host events, batches).

Without a housekeeping rule (``rule=None``) a step ends when relaxed and nothing else happens
(the caller runs chemistry and housekeeping itself: scenes with chemistry solve the relaxed
tissue before housekeeping, see :mod:`jaxleaf.mechanics.simulate`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .energy import plastic_base_length
from .geometry import cell_areas
from .metropolis import SafeCache, converged, sweep

#: Exit reasons of :func:`grow_loop`.
DONE, YIELD, DIVIDE, NONFINITE = 0, 1, 2, 3
#: Growth steps one call can record (a call ends after at most this many).
CHUNK = 32


class Partial(NamedTuple):
    """The unfinished growth step carried across a yield exit (all ``()``)."""

    sweeps: jnp.ndarray  # int32
    proposals: jnp.ndarray  # int32
    accepted: jnp.ndarray  # int32
    pending: jnp.ndarray  # bool: the step's relaxation ended; its end is still to do
    hit_cap: jnp.ndarray  # bool: ... by max_sweeps

    @staticmethod
    def zero() -> Partial:
        z = np.zeros((), np.int32)  # numpy: no device op on the host side
        f = np.zeros((), bool)
        return Partial(z, z, z, f, f)


class LoopOut(NamedTuple):
    """What :func:`grow_loop` returns. ``K`` = :data:`CHUNK`."""

    pos: jnp.ndarray  # (N, 2)
    target_area: jnp.ndarray  # (C,)
    cell_type: jnp.ndarray  # (C,)
    n_steps: jnp.ndarray  # () int32 growth steps completed
    sweeps: jnp.ndarray  # (K,) int32 per completed step
    proposals: jnp.ndarray  # (K,) int32
    accepted: jnp.ndarray  # (K,) int32
    hit_cap: jnp.ndarray  # (K,) bool
    energy: jnp.ndarray  # (K,) relaxed energy before the step's housekeeping
    reason: jnp.ndarray  # () int32: DONE | YIELD | DIVIDE | NONFINITE
    divide: jnp.ndarray  # (C,) bool cells to divide (reason DIVIDE)
    partial: Partial  # the unfinished step (reason YIELD)
    base_length: jnp.ndarray | None = None  # (E,) wall-element base lengths (ham.needs_elements)


def long_elements(state, pos, threshold):
    """``(E,)`` elements longer than ``threshold`` whose nodes are both free (VirtualLeaf's
    ``InsertNodes`` never splits an element touching a fixed node)."""
    N = pos.shape[0]
    u, v = state.graph.he_node, state.graph.he_next
    d = pos[jnp.minimum(v, N - 1)] - pos[jnp.minimum(u, N - 1)]
    fixed = state.graph.node_fixed
    free = ~fixed[jnp.minimum(u, N - 1)] & ~fixed[jnp.minimum(v, N - 1)]
    # squared lengths: no sqrt, and the host's hypot agrees but for round-off at the threshold
    # (then the host inserts nothing and the loop goes on after one more sweep)
    long = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] > threshold * threshold
    return state.graph.he_mask & free & long


@functools.partial(jax.jit, static_argnames=("ham", "criterion", "proposal", "check_simple",
                                             "yielding", "screen"))
def grow_loop(state, ham, rule, params, key, step0, base_area, max_steps, max_sweeps,
              min_sweeps, yield_threshold, partial: Partial, *, criterion: str = "virtualleaf",
              proposal: str = "square", check_simple: bool = True,
              yielding: bool = True, screen: bool = True) -> LoopOut:
    """Run growth steps on the device until the host must act (module docstring).

    Args:
        state: padded tissue state (its ``pos``, ``target_area`` and ``cell_type`` evolve).
        ham: the enabled energy terms (static). rule: housekeeping rule
            ``(state, areas, base_area) -> Housekeeping`` or ``None``.
        params: :class:`MechParams` (traced). key: the run's base PRNG key.
        step0: () int, the global index of the first step of this call.
        base_area: () VirtualLeaf's base area (division threshold reference).
        max_steps: () int <= :data:`CHUNK`, growth steps to complete at most.
        max_sweeps, min_sweeps: per growth step. yield_threshold: () element length that yields.
        partial: the unfinished step of a previous call (:meth:`Partial.zero` at a step start).
        criterion, proposal, check_simple, screen: as :func:`jaxleaf.mechanics.metropolis.relax`
        (the
            screen's cache is measured in the call's first sweep and carried across its sweeps).
        yielding: test for long elements after every sweep (static).
    Returns:
        :class:`LoopOut`.
    """
    dt = state.data.pos.dtype
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), params)
    n_mov = jnp.maximum(jnp.sum(state.graph.node_mask & ~state.graph.node_fixed), 1)
    K = CHUNK
    i32 = jnp.int32

    class C(NamedTuple):
        pos: jnp.ndarray
        cache: SafeCache | None
        ta: jnp.ndarray
        ct: jnp.ndarray
        k: jnp.ndarray
        part: Partial
        reason: jnp.ndarray
        divide: jnp.ndarray
        sw: jnp.ndarray
        pr: jnp.ndarray
        ac: jnp.ndarray
        cap: jnp.ndarray
        en: jnp.ndarray
        bl: jnp.ndarray | None  # wall-element base lengths, carried only when a term reads them

    plastic = ham.needs_elements

    def with_dyn(c, pos, bl=None):
        st = eqx.tree_at(lambda s: (s.data.pos, s.data.target_area, s.data.cell_type), state,
                         (pos, c.ta, c.ct))
        if plastic:
            st = eqx.tree_at(lambda s: s.data.he_base_length, st, c.bl if bl is None else bl)
        return st

    def cond(c):
        return (c.reason == DONE) & (c.k < max_steps)

    def body(c):
        part = c.part
        do_sweep = ~part.pending
        skey = jax.random.fold_in(jax.random.fold_in(key, step0 + c.k), part.sweeps)

        def run_sweep(pos, cache, bl):
            st = with_dyn(c, pos)
            if plastic:  # VirtualLeaf2021: Mesh::WallRelaxation before every DisplaceNodes
                bl = plastic_base_length(st, params, pos)
                st = with_dyn(c, pos, bl)
            return sweep(st, ham, params, pos, skey, proposal, check_simple, cache) + (bl,)

        def no_sweep(pos, cache, bl):
            return pos, cache, jnp.zeros((), dt), jnp.zeros((), i32), jnp.zeros((), i32), bl

        pos, cache, d, a, p, bl = jax.lax.cond(do_sweep, run_sweep, no_sweep, c.pos, c.cache,
                                               c.bl)
        s = part.sweeps + do_sweep.astype(i32)
        conv = converged(criterion, d, n_mov, params.energy_threshold) & (s >= min_sweeps)
        capped = s >= max_sweeps
        ended = part.pending | conv | capped
        hit = jnp.where(part.pending, part.hit_cap, ~conv & capped)
        if yielding:
            need_yield = do_sweep & jnp.any(long_elements(state, pos, yield_threshold))
        else:
            need_yield = jnp.zeros((), bool)
        part = Partial(s, part.proposals + p, part.accepted + a, ended & need_yield,
                       hit & need_yield)
        finish = ended & ~need_yield

        def end_step(c):
            st = with_dyn(c, pos, bl)
            energy = ham.energy(st, params)
            finite = jnp.isfinite(energy) & jnp.all(
                jnp.where(state.graph.node_mask[:, None], jnp.isfinite(pos), True))
            if rule is not None:
                hk = rule(st, cell_areas(st), base_area)
                ta = hk.target_area.astype(c.ta.dtype)
                ct = hk.cell_type.astype(c.ct.dtype)
                divide = hk.divide & state.graph.cell_mask
            else:
                ta, ct, divide = c.ta, c.ct, jnp.zeros_like(state.graph.cell_mask)
            reason = jnp.where(~finite, NONFINITE, jnp.where(jnp.any(divide), DIVIDE, DONE))
            j = c.k
            return c._replace(
                ta=jnp.where(finite, ta, c.ta), ct=jnp.where(finite, ct, c.ct), k=c.k + 1,
                part=Partial.zero(), reason=reason.astype(i32), divide=divide,
                sw=c.sw.at[j].set(s), pr=c.pr.at[j].set(part.proposals),
                ac=c.ac.at[j].set(part.accepted), cap=c.cap.at[j].set(hit),
                en=c.en.at[j].set(energy))

        def mid_step(c):
            return c._replace(part=part,
                              reason=jnp.where(need_yield, YIELD, DONE).astype(i32))

        return jax.lax.cond(finish, end_step, mid_step, c._replace(pos=pos, cache=cache, bl=bl))

    zk = jnp.zeros(K, i32)
    cache = SafeCache.unmeasured(state) if screen and check_simple else None
    init = C(pos=state.data.pos, cache=cache, ta=state.data.target_area, ct=state.data.cell_type,
             k=jnp.zeros((), i32),
             part=Partial(*[jnp.asarray(x) for x in partial]), reason=jnp.zeros((), i32),
             divide=jnp.zeros_like(state.graph.cell_mask), sw=zk, pr=zk, ac=zk,
             cap=jnp.zeros(K, bool), en=jnp.zeros(K, dt),
             bl=state.data.he_base_length if plastic else None)
    c = jax.lax.while_loop(cond, body, init)
    return LoopOut(pos=c.pos, target_area=c.ta, cell_type=c.ct, n_steps=c.k, sweeps=c.sw,
                   proposals=c.pr, accepted=c.ac, hit_cap=c.cap, energy=c.en, reason=c.reason,
                   divide=c.divide, partial=c.part, base_length=c.bl)
