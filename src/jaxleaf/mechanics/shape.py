"""Shape observables of a tissue, differentiable in the node positions (issue #20).

What a segmented microscope image gives, cell by cell: areas, perimeters, aspect ratios, cell
lengths, the length of the wall between two neighbouring cells, and node positions. Each is a
pure function of ``(state, pos)`` over the padded state (padded cells give 0), so it can be
composed with :func:`jaxleaf.mechanics.equilibrium.equilibrium` and differentiated with respect to
the mechanical parameters. Units: VirtualLeaf lengths (areas in length^2); aspect ratio and the
others as defined below.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..tissue.packing import TissueState
from .geometry import cell_lengths, cell_perimeters, cell_sums, central_moments, wall_lengths


def areas(state: TissueState, pos) -> jnp.ndarray:
    """``(C,)`` cell areas (Green's theorem)."""
    return jnp.where(state.graph.cell_mask, cell_sums(state, pos).a, 0.0)


def perimeters(state: TissueState, pos) -> jnp.ndarray:
    """``(C,)`` cell perimeters (sum of the cell's element lengths)."""
    return jnp.where(state.graph.cell_mask, cell_perimeters(state, pos), 0.0)


def aspect_ratios(state: TissueState, pos) -> jnp.ndarray:
    """``(C,)`` aspect ratio ``sqrt(lambda_max / lambda_min)`` of each cell's second area moment
    (the axis ratio of the cell's inertia ellipse; 1 for a circle or a regular polygon, and not
    differentiable there). Padded cells: 0."""
    mxx, mxy, myy = central_moments(cell_sums(state, pos, moments=True))
    half_tr = (mxx + myy) / 2
    d = (mxx - myy) / 2
    disc2 = d * d + mxy * mxy
    ok = disc2 > 0  # double where: finite gradients at isotropic and padded cells
    disc = jnp.where(ok, jnp.sqrt(jnp.where(ok, disc2, 1.0)), 0.0)
    lo, hi = half_tr - disc, half_tr + disc
    good = state.graph.cell_mask & (lo > 0)
    return jnp.where(good, jnp.sqrt(jnp.where(good, hi / jnp.where(good, lo, 1.0), 1.0)), 0.0)


def lengths(state: TissueState, pos) -> jnp.ndarray:
    """``(C,)`` VirtualLeaf's cell length ``4 sqrt(lambda_max / a)`` (the cell-length term's)."""
    return jnp.where(state.graph.cell_mask, cell_lengths(state, pos), 0.0)


def node_positions(state: TissueState, pos) -> jnp.ndarray:
    """``(N, 2)`` node positions (0 for padding)."""
    return jnp.where(state.graph.node_mask[:, None], pos, 0.0)


#: Per-cell observables by name (the ``observable`` column of a shape data file).
CELL_OBSERVABLES = {"area": areas, "perimeter": perimeters, "aspect_ratio": aspect_ratios,
                    "length": lengths}


def cell_observables(state: TissueState, pos, names) -> jnp.ndarray:
    """``(C, K)`` the named per-cell observables stacked."""
    return jnp.stack([CELL_OBSERVABLES[n](state, pos) for n in names], axis=-1)


def wall_index(state: TissueState, pairs) -> np.ndarray:
    """``(W,)`` int: for each wall of a concrete state, the row of ``pairs (K, 2)`` (cell
    indices, order free) it lies between, or ``K`` (no pair). Raises ValueError for a pair that
    shares no wall."""
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    K = len(pairs)
    wc = np.sort(np.asarray(state.graph.wall_cells), axis=1)
    live = np.asarray(state.graph.wall_mask)
    key = {(int(a), int(b)): k for k, (a, b) in enumerate(np.sort(pairs, axis=1))}
    out = np.full(len(wc), K, np.int32)
    for w in np.nonzero(live)[0]:
        k = key.get((int(wc[w, 0]), int(wc[w, 1])))
        if k is not None:
            out[w] = k
    missing = sorted(set(range(K)) - set(out.tolist()))
    if missing:
        a, b = pairs[missing[0]]
        raise ValueError(f"cells {a} and {b} share no wall")
    return out


def pair_wall_lengths(state: TissueState, pos, index, n_pairs: int) -> jnp.ndarray:
    """``(K,)`` length of the wall between each neighbour pair (``index`` from
    :func:`wall_index`; a pair joined by several walls gets their sum)."""
    return jax.ops.segment_sum(wall_lengths(state, pos), jnp.asarray(index), n_pairs)
