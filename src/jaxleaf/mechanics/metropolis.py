"""Checkerboard Metropolis relaxation of node positions (jitted).

One Monte Carlo step (sweep) visits the colours of the conflict-graph colouring in a random order
(a random order satisfies detailed balance). Within a colour every movable node proposes
``x' = x + xi r`` at once (``r`` uniform in the unit square centred at 0, VirtualLeaf's proposal,
or in the unit disk, the paper's); because no two same-coloured nodes share a cell, the summed
corner energy changes are the exact dH of each move (tests check this against full energy
differences; not with ``WallElements(rule="virtualleaf_corner")``, whose corner changes, as
VirtualLeaf2021's, are the changes of no energy: ``Hamiltonian.exact_dH`` is then False, and
the reported energy is the per-element one). A move is rejected if it makes any cell's area
non-positive, if one of the node's new elements properly crosses another element of a cell that
owns the node, or (margin nodes) if a new outline element crosses another outline element. Fixed
nodes are not in the colour tables.

Screening (exact, cheaper): the simple-polygon test is most of a sweep's work, yet in a tissue
whose cells are much larger than a step it never fails. A :class:`SafeCache` holds, measured at
positions ``x0``, each node's smallest distance ``d`` from its elements to the other elements of its
cells (the pairs the test checks) and, for margin nodes, from its outline elements to the other
outline elements. Segment distance is 1-Lipschitz in each end point, so if every node sharing a
cell with node ``i`` has moved at most ``m`` since ``x0`` (at most ``m + r`` when ``i`` is tested,
``r`` >= any proposal length, each node moving once per sweep), the distance between one of ``i``'s
elements and another element of its cell is now at least ``d - 2 (m + r)``, and ``i``'s new element
lies within ``r`` of its old one: with ``d > 2 m + 3 r`` no crossing is possible. At the outline
the other same-coloured margin nodes' proposed elements add one more ``r``: ``d > 2 m_out + 4 r``
(``m_out`` over all outline nodes). A colour with no node failing these bounds skips the test (its
answer is known: nothing crosses); any other colour runs it in full. The cache is measured again
at a sweep's start when displacements have made a quarter of the colours more risky than at the
measurement. Decisions are
exactly those of the test in every colour (tests compare trajectories bit for bit). In float
arithmetic the test itself could misjudge only segments within round-off of touching, which the
screen never passes (its margins are whole step lengths).

Relaxation repeats sweeps until a criterion holds, or ``max_sweeps`` is reached (reported):
- ``"virtualleaf"``: the accepted dH of one sweep is above ``-energy_threshold`` (absolute; big
  tissues need more sweeps, as in VirtualLeaf);
- ``"per_node"``: the accepted dH of one sweep divided by the number of movable nodes is above
  ``-energy_threshold`` (size independent: each node's share of the relaxation is small).

Randomness: the caller passes a key per relaxation; sweep ``s`` uses ``fold_in(key, s)``, split
into a colour-order key ``ko`` and a draw key ``kd``. The colour order is the argsort of one
uniform draw per colour id ``g``, from ``fold_in(ko, g)`` (the ``n_colours`` colours in use; unused
slots last); node ``i``'s proposal and acceptance draw come from ``fold_in(kd, i)``
(:func:`node_draws`), drawn for all ``N`` node slots at once and gathered per colour. Node ids and
colours are the host tissue's (:func:`jaxleaf.tissue.packing.pack` pads after them), so a node's
numbers depend only on (key, sweep, node id): one seed gives bit-identical runs, and the same
tissue packed at any capacity (alone, or as a batch member padded to the batch's capacity) draws
the same numbers (tests/mechanics/test_padding_independence.py). Per-id keys rather than one flat
draw over ``N``: ``uniform(k, (N,))`` is the prefix of a longer draw only with
``jax_threefry_partitionable`` on, a user setting (on by default in the jax used here, 0.10).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..arrays import Array, ArrayLike, Bool, Float, Int, PRNGKey
from ..tissue.packing import TissueState
from .energy import Corner, Hamiltonian, MechParams, plastic_base_length
from .geometry import CellSums, cell_sums, edge_sums, reference_points


class RelaxStats(NamedTuple):
    """What :func:`relax` did (0-d arrays; ``*batch``: a member axis in a batch)."""

    sweeps: Int[Array, "*batch"]  # sweeps run
    proposals: Int[Array, "*batch"]  # node proposals made
    accepted: Int[Array, "*batch"]  # proposals accepted
    dH: Float[Array, "*batch"]  # accepted energy change over the relaxation [energy units]
    last_dH: Float[Array, "*batch"]  # accepted energy change in the last sweep
    hit_cap: Bool[Array, "*batch"]  # stopped by max_sweeps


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


def max_step(stepsize, proposal: str):
    """The longest move :func:`node_draws` can propose: half the square's diagonal, or the disk's
    radius (with a little slack for round-off in the proposal itself)."""
    return stepsize * ((0.5 ** 0.5) if proposal == "square" else 1.0) * (1 + 1e-9)


def per_id_uniform(key, n: int, k: int, dtype):
    """``(n, k)`` uniform draws in [0, 1) whose row ``i`` is ``uniform(fold_in(key, i), (k,))``:
    a row depends on (key, id ``i``) alone, not on ``n`` (a capacity), under either setting of
    ``jax_threefry_partitionable`` (one flat draw over ``n`` rows is the prefix of a longer one
    only with that flag on; tests/mechanics/test_padding_independence.py checks both)."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n, dtype=jnp.uint32))
    return jax.vmap(lambda kk: jax.random.uniform(kk, (k,), dtype))(keys)


def node_draws(key, n: int, dtype, stepsize, proposal: str):
    """One sweep's random numbers of node ids ``0 .. n-1`` (module docstring, "Randomness"):
    proposals ``dx`` ``(n, 2)`` [length units] (``"square"``: uniform in the square of side
    ``stepsize`` centred at 0, VirtualLeaf's; ``"disk"``: uniform in the disk of radius
    ``stepsize``, the paper's) and acceptance draws ``u`` ``(n,)`` in [0, 1); node ``i``'s three
    numbers are :func:`per_id_uniform` row ``i``."""
    d = per_id_uniform(key, n, 3, dtype)
    if proposal == "disk":
        r = jnp.sqrt(d[:, 0])
        t = (2 * jnp.pi) * d[:, 1]
        dx = stepsize * jnp.stack([r * jnp.cos(t), r * jnp.sin(t)], axis=-1)
    else:
        dx = stepsize * (d[:, :2] - 0.5)
    return dx, d[:, 2]


def _simple_bad(state: TissueState, pos, nodes, x_new, g):
    """``(S,)`` bool: does node slot ``i``'s move to ``x_new[i]`` make one of its new elements
    properly cross another element of a cell that owns the node, or (margin nodes) a new outline
    element cross another outline element? (The exact test of the module docstring.)"""
    E = state.graph.he_node.shape[0]
    S = nodes.shape[0]
    # ... no new element may cross another element of the same cell ...
    prank = state.graph.col_pair_rank[g]  # (P,)
    pmask = prank < S
    xa = x_new[jnp.minimum(prank, S - 1)]
    pu, pv = pos[state.graph.col_pair_u[g]], pos[state.graph.col_pair_v[g]]
    hit = (_crosses(pos[state.graph.col_pair_a1[g]], xa, pu, pv)
           & state.graph.col_pair_free1[g]) | (
        _crosses(xa, pos[state.graph.col_pair_a2[g]], pu, pv) & state.graph.col_pair_free2[g])
    bad = jax.ops.segment_max(hit & pmask, prank, S) > 0
    # ... and (margin nodes) no new outline element may cross another outline element.
    mrank = state.graph.colour_margin[g]  # (Sm,) rank into nodes, sentinel S
    mvalid = mrank < S
    mr = jnp.minimum(mrank, S - 1)
    mnode = nodes[mr]
    mx = x_new[mr]
    op, on = state.graph.out_prev[mnode], state.graph.out_next[mnode]
    B = state.graph.margin_hes
    bmask = (B < E)[None, :]
    bu, bv = state.graph.he_node[B][None, :], state.graph.he_next[B][None, :]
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
    return bad | jnp.zeros(S, bool).at[mrank].max(hits & mvalid, mode="drop")


def _slot_order_sum(x):
    """The sum of ``x`` ``(S,)`` as a scatter-add into one segment, which XLA:CPU applies in
    update order, so the trailing zeros of padded slots leave it bit-identical at every ``S``
    (checked: tests/mechanics/test_padding_independence.py compares a relaxation's dH at two
    capacities; not checked on a GPU, where scatter-adds need not run in order). ``jnp.sum``'s
    reduction tree depends on the length: with it a sweep's dH differed in its last bit between
    capacities (2.3375648347568054 against ...045 after 60 sweeps), and the convergence criterion
    reads that dH."""
    return jax.ops.segment_sum(x, jnp.zeros(x.shape, jnp.int32), 1, indices_are_sorted=True)[0]


def colour_batch(state: TissueState, ham: Hamiltonian, params: MechParams, pos, ref, sums, g, key,
                 proposal: str = "square", check_simple: bool = True, draws=None, risky=None):
    """Propose and accept/reject moves of all nodes of colour ``g``.

    Work is laid out flat per colour: ``S`` node slots, ``Sc`` corner slots (each corner knows its
    node's slot) and ``P`` (corner, element of the same cell) pairs for the crossing test; per-node
    results are segment sums / maxima over corners and pairs. Returns the new positions
    ``(N, 2)``, the updated cell sums, and the colour's accepted dH, accepted and proposed counts.
    ``ref`` ``(C, 2)`` are the reference points the ``sums`` are relative to. ``draws``: the
    sweep's per-node ``(dx (N, 2), u (N,))`` from :func:`node_draws` (drawn once per sweep: one RNG
    program per sweep, not per colour); without them they are drawn here from ``key``.
    """
    N = state.data.pos.shape[0]
    E = state.graph.he_node.shape[0]
    C = state.graph.cell_mask.shape[0]
    moments = ham.needs_moments
    nodes = state.graph.colour_nodes[g]  # (S,)
    S = nodes.shape[0]
    valid = nodes < N
    if draws is None:
        draws = node_draws(key, N, pos.dtype, params.mc_stepsize, proposal)
    # Per node id (module docstring, "Randomness"); padded slots (sentinel N, out of range) read
    # no node's draw and are never accepted.
    dx, u = draws[0][nodes], draws[1][nodes]
    x = pos[nodes]
    x_new = x + dx
    hc = state.graph.col_corners[g]  # (Sc,)
    rank = state.graph.col_corner_rank[g]
    cmask = hc < E
    rk = jnp.minimum(rank, S - 1)
    cell = state.graph.col_corner_cell[g]
    ip, inx = state.graph.col_corner_prev[g], state.graph.col_corner_next[g]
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
    elem = {}
    if ham.needs_elements:  # the per-element values of the corner's two elements
        hcc = jnp.minimum(hc, E - 1)
        hpc = jnp.minimum(state.graph.he_previ[hcc], E - 1)
        elem = dict(s_prev=state.data.he_stiffness[hpc], s_next=state.data.he_stiffness[hcc],
                    bl_prev=state.data.he_base_length[hpc], bl_next=state.data.he_base_length[hcc])
    k = Corner(
        x=xr, x_new=xnr, xp=xpr, xn=xnnr, cell=cell, sums=csums, dsums=dsums,
        w_prev=jnp.where(state.graph.col_corner_mprev[g], rps, 1.0),
        w_next=jnp.where(state.graph.col_corner_mnext[g], rps, 1.0), **elem,
    )
    dH = jax.ops.segment_sum(jnp.where(cmask, ham.corner_dH(state, params, k), 0.0), rank, S)
    # Geometric admissibility: no cell area may become non-positive ...
    bad_c = cmask & ((csums.a + dsums.a) <= 0)
    bad = jax.ops.segment_max(bad_c, rank, S) > 0
    if check_simple:
        # ... and the exact simple-polygon test (below), unless no node of this colour can reach
        # an element it could cross (``risky``, from a :class:`SafeCache`): then the test's answer
        # is "no crossing" for every node, known without running it.
        if risky is None:
            bad = bad | _simple_bad(state, pos, nodes, x_new, g)
        else:
            # (closures, not operands: the branches then read only the state fields they use)
            bad = bad | jax.lax.cond(jnp.any(risky),
                                     lambda: _simple_bad(state, pos, nodes, x_new, g),
                                     lambda: jnp.zeros(S, bool))
    # Metropolis: accept if dH < -T log u (at T = 0: only strictly downhill moves).
    acc = valid & ~bad & (dH < -params.T * jnp.log(u))
    xs = jnp.where(acc[:, None], x_new, x)
    pos = pos.at[nodes].set(xs, mode="drop")
    amask = acc[rk] & cmask
    tgt = jnp.where(amask, cell, C)
    sums = CellSums(
        *[None if v is None else v.at[tgt].add(jnp.where(amask, d, 0.0), mode="drop")
          for v, d in zip(sums, dsums)]
    )
    i32 = jnp.int32
    return (pos, sums, _slot_order_sum(jnp.where(acc, dH, 0.0)), jnp.sum(acc, dtype=i32),
            jnp.sum(valid, dtype=i32))


class SafeCache(NamedTuple):
    """What the screen of the exact admissibility test knows (module docstring, "Screening").

    Distances are squared; ``inf`` where a node slot has no such element (or no node).
    """

    x0: jnp.ndarray  # (N, 2) positions the distances were measured at
    d_pair: jnp.ndarray  # (G, S) min over the node's (corner, element) pairs at x0
    d_margin: jnp.ndarray  # (G, S) margin nodes: min over (outline element, outline element)
    n_risky: jnp.ndarray  # () int32 colours with a node risky at x0 itself (no displacement)

    @staticmethod
    def unmeasured(state: TissueState) -> SafeCache:
        """A cache that the first sweep measures (every node risky, and stale by construction):
        the measurement then exists once in a program, inside the sweep (on the 256-cell state:
        the screen's extra tracing and lowering went away, its extra XLA compile time went from
        +54 % to +46 % of the unscreened relaxation's)."""
        G, S = state.graph.colour_nodes.shape
        z = jnp.zeros((G, S), state.data.pos.dtype)
        return SafeCache(state.data.pos, z, z, jnp.asarray(-(G + 1), jnp.int32))


def _seg_dist2(a, b, c, d):
    """Squared distance between segments ab and cd ``(..., 2)``; 0 when they cross. (Written per
    coordinate: reductions over a trailing axis of 2 were several times slower on the CPU.)"""
    ax, ay, bx, by = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    cx, cy, dx, dy = c[..., 0], c[..., 1], d[..., 0], d[..., 1]

    def point_seg(px, py, ax, ay, bx, by):
        ux, uy = bx - ax, by - ay
        den = ux * ux + uy * uy
        t = jnp.clip(((px - ax) * ux + (py - ay) * uy) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
        qx, qy = px - ax - t * ux, py - ay - t * uy
        return qx * qx + qy * qy

    d2 = jnp.minimum(
        jnp.minimum(point_seg(ax, ay, cx, cy, dx, dy), point_seg(bx, by, cx, cy, dx, dy)),
        jnp.minimum(point_seg(cx, cy, ax, ay, bx, by), point_seg(dx, dy, ax, ay, bx, by)))
    return jnp.where(_crosses(a, b, c, d), 0.0, d2)


def safe_cache(state: TissueState, pos, stepsize) -> SafeCache:
    """Measure, at ``pos`` ``(N, 2)``, every distance the exact test's crossings depend on: for
    each node the nearest (own element, other element of the same cell) pair, the pairs of
    :func:`_simple_bad`, and for margin nodes the nearest (own outline element, other outline
    element) pair. Colour by colour over the same tables as the exact test: about one sweep's
    exact tests."""
    N = pos.shape[0]
    E = state.graph.he_node.shape[0]
    G, S = state.graph.colour_nodes.shape
    dt = pos.dtype
    inf = jnp.asarray(jnp.inf, dt)
    B = state.graph.margin_hes
    bu, bv = state.graph.he_node[B][None, :], state.graph.he_next[B][None, :]
    pbu, pbv = pos[bu], pos[bv]

    def to_outline(a, b, ia, ib):  # (Sm, 2) segments with end nodes ia, ib (Sm,)
        ok = (B < E)[None, :] & (bu != ia[:, None]) & (bv != ia[:, None]) & (
            bu != ib[:, None]) & (bv != ib[:, None])
        d = _seg_dist2(a[:, None, :], b[:, None, :], pbu, pbv)
        return jnp.min(jnp.where(ok, d, inf), axis=-1)

    def colour(g, c):
        d_pair, d_margin = c
        nodes = state.graph.colour_nodes[g]
        x = pos[nodes]
        prank = state.graph.col_pair_rank[g]
        pmask = prank < S
        xa = x[jnp.minimum(prank, S - 1)]
        pu, pv = pos[state.graph.col_pair_u[g]], pos[state.graph.col_pair_v[g]]
        d1 = jnp.where(state.graph.col_pair_free1[g],
                       _seg_dist2(pos[state.graph.col_pair_a1[g]], xa, pu, pv), inf)
        d2 = jnp.where(state.graph.col_pair_free2[g],
                       _seg_dist2(xa, pos[state.graph.col_pair_a2[g]], pu, pv), inf)
        dp = jax.ops.segment_min(jnp.where(pmask, jnp.minimum(d1, d2), inf), prank, S)
        dp = jnp.where(nodes < N, dp, inf)
        mrank = state.graph.colour_margin[g]
        mnode = nodes[jnp.minimum(mrank, S - 1)]
        op, on = state.graph.out_prev[mnode], state.graph.out_next[mnode]
        xm = pos[mnode]
        dm = jnp.minimum(to_outline(pos[op], xm, op, mnode),
                         to_outline(xm, pos[on], mnode, on))
        dm = jnp.full((S,), inf).at[mrank].min(jnp.where(mrank < S, dm, inf), mode="drop")
        return d_pair.at[g].set(dp), d_margin.at[g].set(dm)

    full = jnp.full((G, S), inf)
    d_pair, d_margin = jax.lax.fori_loop(0, state.graph.n_colours, colour, (full, full))
    valid = state.graph.colour_nodes < N
    risky = _risky(d_pair, d_margin, jnp.zeros((G, S), dt), jnp.zeros((), dt), stepsize)
    return SafeCache(pos, d_pair, d_margin, jnp.sum(jnp.any(risky & valid, axis=1),
                                                    dtype=jnp.int32))


def _risky(d_pair, d_margin, m_node, m_out, r):
    """Node slots whose exact test could fail (module docstring, "Screening"): ``m_node``, the
    largest displacement since the cache of any node sharing a cell with the node, ``m_out`` that
    of any outline node, ``r`` the largest proposal length."""
    lim_p = 2.0 * m_node + 3.0 * r
    lim_m = 2.0 * m_out + 4.0 * r
    return (d_pair <= lim_p * lim_p) | (d_margin <= lim_m * lim_m)


def _displacement_bounds(state: TissueState, pos, x0):
    """``(N,)`` per node the largest displacement ``|pos - x0|`` over the nodes of its cells, and
    ``()`` the largest over the outline nodes."""
    N = pos.shape[0]
    C = state.graph.cell_mask.shape[0]
    d = pos - x0
    disp = jnp.where(state.graph.node_mask, jnp.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]), 0.0)
    hn = jnp.minimum(state.graph.he_node, N - 1)
    per_cell = jax.ops.segment_max(jnp.where(state.graph.he_mask, disp[hn], 0.0),
                                   state.graph.he_cell, C)
    per_cell = jnp.maximum(per_cell, 0.0)
    m_node = jax.ops.segment_max(
        jnp.where(state.graph.he_mask, per_cell[jnp.minimum(state.graph.he_cell, C - 1)], 0.0),
        state.graph.he_node, N)
    m_out = jnp.max(jnp.where(state.graph.node_boundary, disp, 0.0))
    return jnp.maximum(m_node, 0.0), m_out


def sweep(state: TissueState, ham: Hamiltonian, params: MechParams, pos, key,
          proposal: str = "square", check_simple: bool = True, cache: SafeCache | None = None):
    """One Monte Carlo step over all colours in a random order. Returns
    ``(pos, cache, dH, accepted, proposals)``.

    With a ``cache`` (:func:`safe_cache`) the exact admissibility test runs only in colours with a
    risky node, and the cache is measured again at the sweep's start when displacements since it
    was measured made a quarter of the colours more risky (module docstring, "Screening"); the
    accept/reject decisions are those of ``cache=None`` (the exact test in every colour).
    """
    G, S = state.graph.colour_nodes.shape
    N = pos.shape[0]
    ko, kd = jax.random.split(key)
    # Random permutation of the colours in use (unused colour slots sort last). Colour ids come
    # from the host colouring and colour g's draw depends on (key, g) alone, so the order does
    # not depend on the capacity G.
    prio = per_id_uniform(ko, G, 1, pos.dtype)[:, 0] + (jnp.arange(G) >= state.graph.n_colours)
    order = jnp.argsort(prio)
    # Every proposal and acceptance draw of the sweep at once, per node id: on a CPU each
    # random-number program is a fixed cost, which per colour was a sizeable part of a small
    # tissue's sweep.
    draws = node_draws(kd, N, pos.dtype, params.mc_stepsize, proposal)
    ref = reference_points(state, pos)
    sums = cell_sums(state, pos, ref, moments=ham.needs_moments)
    screen = check_simple and cache is not None
    if screen:
        r = max_step(params.mc_stepsize, proposal)
        m_node, m_out = _displacement_bounds(state, pos, cache.x0)
        valid = state.graph.colour_nodes < N
        risky = _risky(cache.d_pair, cache.d_margin, m_node[state.graph.colour_nodes], m_out, r)
        n_risky = jnp.sum(jnp.any(risky & valid, axis=1), dtype=jnp.int32)
        # A new measurement costs about the test in every colour; a risky colour costs the test
        # in that colour: measure again once a quarter of the colours more than at the
        # measurement are risky (on a 64-cell tissue, measuring whenever one more node was
        # risky re-measured in 15 of 50 sweeps).
        stale = n_risky > cache.n_risky + jnp.maximum(state.graph.n_colours // 4, 1)
        cache = jax.lax.cond(stale, lambda: safe_cache(state, pos, r), lambda: cache)
        m_node = jnp.where(stale, 0.0, m_node)
        m_out = jnp.where(stale, 0.0, m_out)
        # (G, S): the bounds are the sweep's start's, so one table serves every colour
        risky = valid & _risky(cache.d_pair, cache.d_margin, m_node[state.graph.colour_nodes],
                               m_out,
                               r)

    def body(i, carry):
        pos, sums, dh, na, npr = carry
        g = order[i]
        pos, sums, d, a, p = colour_batch(
            state, ham, params, pos, ref, sums, g, None, proposal, check_simple,
            draws=draws, risky=risky[g] if screen else None)
        return pos, sums, dh + d, na + a, npr + p

    z = jnp.zeros((), jnp.int32)
    pos, _, dh, na, npr = jax.lax.fori_loop(
        0, state.graph.n_colours, body, (pos, sums, jnp.zeros((), pos.dtype), z, z)
    )
    return pos, cache, dh, na, npr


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


@functools.partial(jax.jit, static_argnames=("ham", "criterion", "proposal", "check_simple",
                                             "screen"))
def relax(state: TissueState, ham: Hamiltonian, params: MechParams, key: PRNGKey,
          max_sweeps: Int[ArrayLike, ""], criterion: str = "virtualleaf",
          proposal: str = "square", min_sweeps: Int[ArrayLike, ""] = 1,
          check_simple: bool = True, screen: bool = True) -> tuple[TissueState, RelaxStats]:
    """Relax node positions by Metropolis sweeps until the criterion holds (see module docstring).

    Args:
        state: padded tissue state; only ``pos`` changes.
        ham: enabled energy terms (static structure).
        params: mechanical parameters (traced).
        key: PRNG key of this relaxation.
        max_sweeps: cap on sweeps (traced int).
        criterion: ``"virtualleaf"`` or ``"per_node"``; ``"fixed"`` runs exactly ``max_sweeps``.
        check_simple: run the exact simple-polygon test (off: only areas must stay positive).
        screen: skip that test where a :class:`SafeCache` shows it cannot fail (same decisions;
            off: the test in every colour, the reference the screen is tested against).
    Returns:
        ``(state, RelaxStats)``; with a term that ``needs_elements`` (``wall_elements``) the
        state's ``he_base_length`` has grown plastically before every sweep.
    """
    # Work in the state's precision (a float32 state is not silently promoted by float64 params).
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, state.data.pos.dtype), params)
    n_mov = jnp.maximum(jnp.sum(state.graph.node_mask & ~state.graph.node_fixed), 1)

    cache = SafeCache.unmeasured(state) if screen and check_simple else None
    # Wall-element mechanics: base lengths grow plastically before every sweep, as VirtualLeaf2021
    # runs Mesh::WallRelaxation before every Mesh::DisplaceNodes (src/GUI/VirtualLeaf.cpp
    # TIMESTEP); carried only when a term reads them.
    plastic = ham.needs_elements

    def cond(c):
        pos, cache, s, dh, last, na, npr, done = c[:8]
        return (s < max_sweeps) & ~done

    def body(c):
        pos, cache, s, dh, last, na, npr, done = c[:8]
        st = state
        if plastic:
            st = eqx.tree_at(lambda t: t.data.he_base_length, state, c[8])
            st = eqx.tree_at(lambda t: t.data.he_base_length, st,
                             plastic_base_length(st, params, pos))
        pos, cache, d, a, p = sweep(st, ham, params, pos, jax.random.fold_in(key, s),
                                    proposal, check_simple, cache)
        done = converged(criterion, d, n_mov, params.energy_threshold) & (s + 1 >= min_sweeps)
        out = (pos, cache, s + 1, dh + d, d, na + a, npr + p, done)
        return out + ((st.data.he_base_length,) if plastic else ())

    z = jnp.zeros((), jnp.int32)
    zf = jnp.zeros((), state.data.pos.dtype)
    init = (state.data.pos, cache, z, zf, zf, z, z, jnp.zeros((), bool))
    out = jax.lax.while_loop(cond, body, init + ((state.data.he_base_length,) if plastic else ()))
    pos, _, s, dh, last, na, npr, done = out[:8]
    stats = RelaxStats(sweeps=s, proposals=npr, accepted=na, dH=dh, last_dH=last,
                       hit_cap=~done & (criterion != "fixed"))
    state = eqx.tree_at(lambda t: t.data.pos, state, pos)
    if plastic:
        state = eqx.tree_at(lambda t: t.data.he_base_length, state, out[8])
    return state, stats
