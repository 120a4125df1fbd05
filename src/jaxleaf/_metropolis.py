"""Checkerboard Metropolis relaxation of node positions (jitted).

One Monte Carlo step (sweep) visits the colours of the conflict-graph colouring in a random order
(a random order satisfies detailed balance). Within a colour every movable node proposes
``x' = x + xi r`` at once (``r`` uniform in the unit square centred at 0, VirtualLeaf's proposal,
or in the unit disk, the paper's); because no two same-coloured nodes share a cell, the summed
corner energy changes are the exact dH of each move (tests check this against full energy
differences). A move is rejected if it makes any cell's area non-positive, if one of the node's new
elements properly crosses another element of a cell that owns the node, or (margin nodes) if a new
outline element crosses another outline element. Fixed nodes are not in the colour tables.

Relaxation repeats sweeps until a criterion holds, or ``max_sweeps`` is reached (reported):
- ``"virtualleaf"``: the accepted dH of one sweep is above ``-energy_threshold`` (absolute; big
  tissues need more sweeps, as in VirtualLeaf);
- ``"per_node"``: the accepted dH of one sweep divided by the number of movable nodes is above
  ``-energy_threshold`` (size independent: each node's share of the relaxation is small).

Randomness: the caller passes a key per relaxation; sweep ``s`` uses ``fold_in(key, s)`` and
colour ``g`` ``fold_in(sweep_key, g)``, so one seed gives bit-identical runs.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ._energy import Corner, Hamiltonian, MechParams
from ._geometry import CellSums, cell_sums, edge_sums, reference_points
from ._state import TissueState


class RelaxStats(NamedTuple):
    sweeps: jnp.ndarray  # () int32
    proposals: jnp.ndarray  # () int32 node proposals made
    accepted: jnp.ndarray  # () int32
    dH: jnp.ndarray  # () accepted energy change over the relaxation
    last_dH: jnp.ndarray  # () accepted energy change in the last sweep
    hit_cap: jnp.ndarray  # () bool: stopped by max_sweeps


def _orient(a, b, c):
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        c[..., 0] - a[..., 0]
    )


def _crosses(a, b, c, d):
    """Proper crossing of segments ab and cd (broadcast)."""
    o1, o2 = _orient(a, b, c), _orient(a, b, d)
    o3, o4 = _orient(c, d, a), _orient(c, d, b)
    return (o1 * o2 < 0) & (o3 * o4 < 0)


def _segment_hits(a_pos, b_pos, skip1, skip2, eu, ev, pu, pv, emask):
    """Does the new segment (a_pos, b_pos) ``(..., 2)`` cross any of the edges (pu, pv)
    ``(..., K, 2)`` that is not incident to node ``skip1`` or ``skip2`` ``(...)``?"""
    s1, s2 = skip1[..., None], skip2[..., None]
    ok_edge = emask & (eu != s1) & (ev != s1) & (eu != s2) & (ev != s2)
    hit = _crosses(a_pos[..., None, :], b_pos[..., None, :], pu, pv) & ok_edge
    return jnp.any(hit, axis=-1)


def _propose(key, shape, dtype, stepsize, proposal: str):
    if proposal == "disk":
        k1, k2 = jax.random.split(key)
        r = jnp.sqrt(jax.random.uniform(k1, shape, dtype))
        t = jax.random.uniform(k2, shape, dtype, 0, 2 * jnp.pi)
        return stepsize * jnp.stack([r * jnp.cos(t), r * jnp.sin(t)], axis=-1)
    return stepsize * (jax.random.uniform(key, shape + (2,), dtype) - 0.5)


def colour_batch(state: TissueState, ham: Hamiltonian, params: MechParams, pos, ref, sums, g, key,
                 proposal: str = "square", check_simple: bool = True, draws=None):
    """Propose and accept/reject moves of all nodes of colour ``g``.

    Work is laid out flat per colour: ``S`` node slots, ``Sc`` corner slots (each corner knows its
    node's slot) and ``P`` (corner, element of the same cell) pairs for the crossing test; per-node
    results are segment sums / maxima over corners and pairs. Returns the new positions
    ``(N, 2)``, the updated cell sums, and the colour's accepted dH, accepted and proposed counts.
    ``ref`` ``(C, 2)`` are the reference points the ``sums`` are relative to.
    """
    N = state.pos.shape[0]
    E = state.he_node.shape[0]
    C = state.cell_mask.shape[0]
    moments = ham.needs_moments
    nodes = state.colour_nodes[g]  # (S,)
    S = nodes.shape[0]
    valid = nodes < N
    if draws is None:
        kp, ku = jax.random.split(key)
        dx = _propose(kp, nodes.shape, pos.dtype, params.mc_stepsize, proposal)
        u = jax.random.uniform(ku, nodes.shape, pos.dtype)
    else:  # drawn for the whole sweep at once (one RNG program per sweep, not per colour)
        dx, u = draws
    x = pos[nodes]
    x_new = x + dx
    hc = state.col_corners[g]  # (Sc,)
    rank = state.col_corner_rank[g]
    cmask = hc < E
    rk = jnp.minimum(rank, S - 1)
    cell = state.col_corner_cell[g]
    ip, inx = state.col_corner_prev[g], state.col_corner_next[g]
    r = ref[cell]
    xr, xnr = x[rk] - r, x_new[rk] - r
    xpr, xnnr = pos[ip] - r, pos[inx] - r
    old = [edge_sums(xpr, xr, moments), edge_sums(xr, xnnr, moments)]
    new = [edge_sums(xpr, xnr, moments), edge_sums(xnr, xnnr, moments)]
    dsums = CellSums(
        *[None if a is None else (c + d) - (a + b) for a, b, c, d in zip(*old, *new)]
    )
    csums = CellSums(*[None if v is None else v[cell] for v in sums])
    rps = params.rel_perimeter_stiffness
    k = Corner(
        x=xr, x_new=xnr, xp=xpr, xn=xnnr, cell=cell, sums=csums, dsums=dsums,
        w_prev=jnp.where(state.col_corner_mprev[g], rps, 1.0),
        w_next=jnp.where(state.col_corner_mnext[g], rps, 1.0),
    )
    dH = jax.ops.segment_sum(jnp.where(cmask, ham.corner_dH(state, params, k), 0.0), rank, S)
    # Geometric admissibility: no cell area may become non-positive ...
    bad_c = cmask & ((csums.a + dsums.a) <= 0)
    bad = jax.ops.segment_max(bad_c, rank, S) > 0
    if check_simple:
        # ... no new element may cross another element of the same cell ...
        prank = state.col_pair_rank[g]  # (P,)
        pmask = prank < S
        xa = x_new[jnp.minimum(prank, S - 1)]
        pu, pv = pos[state.col_pair_u[g]], pos[state.col_pair_v[g]]
        hit = (_crosses(pos[state.col_pair_a1[g]], xa, pu, pv) & state.col_pair_free1[g]) | (
            _crosses(xa, pos[state.col_pair_a2[g]], pu, pv) & state.col_pair_free2[g])
        bad = bad | (jax.ops.segment_max(hit & pmask, prank, S) > 0)
        # ... and (margin nodes) no new outline element may cross another outline element.
        mrank = state.colour_margin[g]  # (Sm,) rank into nodes, sentinel S
        mvalid = mrank < S
        mr = jnp.minimum(mrank, S - 1)
        mnode = nodes[mr]
        mx = x_new[mr]
        op, on = state.out_prev[mnode], state.out_next[mnode]
        B = state.margin_hes
        bmask = (B < E)[None, :]
        bu, bv = state.he_node[B][None, :], state.he_next[B][None, :]
        pbu, pbv = pos[bu], pos[bv]
        hits = _segment_hits(pos[op], mx, op, mnode, bu, bv, pbu, pbv, bmask)
        hits = hits | _segment_hits(mx, pos[on], mnode, on, bu, bv, pbu, pbv, bmask)
        # Same-coloured margin nodes share the outline polygon: also test against the proposed
        # outline elements of the other margin nodes of this colour (whichever of those moves is
        # accepted, the new elements cannot cross it; conservative).
        qu = jnp.concatenate([op, mnode])[None, :]
        qv = jnp.concatenate([mnode, on])[None, :]
        qmask = jnp.concatenate([mvalid, mvalid])[None, :]
        pq_u = jnp.concatenate([pos[op], mx])[None, :]
        pq_v = jnp.concatenate([mx, pos[on]])[None, :]
        hits = hits | _segment_hits(pos[op], mx, op, mnode, qu, qv, pq_u, pq_v, qmask)
        hits = hits | _segment_hits(mx, pos[on], mnode, on, qu, qv, pq_u, pq_v, qmask)
        bad = bad | jnp.zeros(S, bool).at[mrank].max(hits & mvalid, mode="drop")
    # Metropolis: accept if dH < -T log u (at T = 0: only strictly downhill moves).
    acc = valid & ~bad & (dH < -params.T * jnp.log(u))
    pos = pos.at[nodes].set(jnp.where(acc[:, None], x_new, x), mode="drop")
    amask = acc[rk] & cmask
    tgt = jnp.where(amask, cell, C)
    sums = CellSums(
        *[None if v is None else v.at[tgt].add(jnp.where(amask, d, 0.0), mode="drop")
          for v, d in zip(sums, dsums)]
    )
    i32 = jnp.int32
    return (pos, sums, jnp.sum(jnp.where(acc, dH, 0.0)), jnp.sum(acc, dtype=i32),
            jnp.sum(valid, dtype=i32))


def sweep(state: TissueState, ham: Hamiltonian, params: MechParams, pos, key,
          proposal: str = "square", check_simple: bool = True):
    """One Monte Carlo step over all colours in a random order. Returns
    ``(pos, dH, accepted, proposals)``."""
    G, S = state.colour_nodes.shape
    ko, kp, ku = jax.random.split(key, 3)
    # Random permutation of the colours in use (unused colour slots sort last).
    prio = jax.random.uniform(ko, (G,), pos.dtype) + (jnp.arange(G) >= state.n_colours)
    order = jnp.argsort(prio)
    # Every proposal and acceptance draw of the sweep at once: on a CPU each random-number
    # program is a fixed cost, which per colour was a sizeable part of a small tissue's sweep.
    dxs = _propose(kp, (G, S), pos.dtype, params.mc_stepsize, proposal)
    us = jax.random.uniform(ku, (G, S), pos.dtype)
    ref = reference_points(state, pos)
    sums = cell_sums(state, pos, ref, moments=ham.needs_moments)

    def body(i, carry):
        pos, sums, dh, na, npr = carry
        g = order[i]
        pos, sums, d, a, p = colour_batch(
            state, ham, params, pos, ref, sums, g, None, proposal, check_simple,
            draws=(dxs[g], us[g]))
        return pos, sums, dh + d, na + a, npr + p

    z = jnp.zeros((), jnp.int32)
    pos, _, dh, na, npr = jax.lax.fori_loop(
        0, state.n_colours, body, (pos, sums, jnp.zeros((), pos.dtype), z, z)
    )
    return pos, dh, na, npr


def converged(criterion: str, d, n_mov, threshold):
    """Has a relaxation converged after a sweep whose accepted energy change is ``d``? (module
    docstring; ``n_mov`` movable nodes; ``"fixed"`` never converges)."""
    if criterion == "virtualleaf":
        return d > -threshold
    if criterion == "per_node":
        return d / n_mov > -threshold
    if criterion == "fixed":
        return jnp.zeros((), bool)
    raise ValueError(f"unknown relaxation criterion {criterion!r}")


@functools.partial(jax.jit, static_argnames=("ham", "criterion", "proposal", "check_simple"))
def relax(state: TissueState, ham: Hamiltonian, params: MechParams, key, max_sweeps,
          criterion: str = "virtualleaf", proposal: str = "square", min_sweeps=1,
          check_simple: bool = True):
    """Relax node positions by Metropolis sweeps until the criterion holds (see module docstring).

    Args:
        state: padded tissue state; only ``pos`` changes.
        ham: enabled energy terms (static structure).
        params: mechanical parameters (traced).
        key: PRNG key of this relaxation.
        max_sweeps: cap on sweeps (traced int).
        criterion: ``"virtualleaf"`` or ``"per_node"``; ``"fixed"`` runs exactly ``max_sweeps``.
    Returns:
        ``(state, RelaxStats)``.
    """
    # Work in the state's precision (a float32 state is not silently promoted by float64 params).
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, state.pos.dtype), params)
    n_mov = jnp.maximum(jnp.sum(state.node_mask & ~state.node_fixed), 1)

    def cond(c):
        pos, s, dh, last, na, npr, done = c
        return (s < max_sweeps) & ~done

    def body(c):
        pos, s, dh, last, na, npr, done = c
        pos, d, a, p = sweep(state, ham, params, pos, jax.random.fold_in(key, s), proposal,
                             check_simple)
        done = converged(criterion, d, n_mov, params.energy_threshold) & (s + 1 >= min_sweeps)
        return pos, s + 1, dh + d, d, na + a, npr + p, done

    z = jnp.zeros((), jnp.int32)
    zf = jnp.zeros((), state.pos.dtype)
    pos, s, dh, last, na, npr, done = jax.lax.while_loop(
        cond, body, (state.pos, z, zf, zf, z, z, jnp.zeros((), bool))
    )
    stats = RelaxStats(sweeps=s, proposals=npr, accepted=na, dH=dh, last_dH=last,
                       hit_cap=~done & (criterion != "fixed"))
    return eqx.tree_at(lambda t: t.pos, state, pos), stats
