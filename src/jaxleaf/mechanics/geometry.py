"""Vectorised cell and wall geometry over padded states (jax).

All per-cell quantities are sums over the directed wall elements of each cell (Green's theorem),
lifted with ``jax.ops.segment_sum`` (padded elements carry the sentinel cell id and are dropped).
Coordinates are taken relative to a per-cell reference point so that float32 keeps its digits for
cells far from the origin.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..arrays import AnyArray, Array, Float, Positions
from ..tissue.packing import TissueState
from ..tissue.tissue import long_axis


class CellSums(NamedTuple):
    """Green's-theorem sums per cell, relative to the cell's reference point ``ref``.

    ``a``: area; ``sx, sy``: first moments; ``ixx, ixy, iyy``: second moments. The moment fields
    are ``None`` when only areas were asked for (a scene without the cell-length term never
    computes moments).
    """

    # (C,) per cell; (E,) per element in edge_sums' contributions
    a: Float[Array, "*n"]
    sx: Float[Array, "*n"] | None = None
    sy: Float[Array, "*n"] | None = None
    ixx: Float[Array, "*n"] | None = None
    ixy: Float[Array, "*n"] | None = None
    iyy: Float[Array, "*n"] | None = None


def edge_sums(p: Float[Array, "*n 2"], q: Float[Array, "*n 2"], moments: bool) -> CellSums:
    """Contribution of the directed edge ``p -> q`` (coordinates relative to the reference)."""
    x, y = p[..., 0], p[..., 1]
    xn, yn = q[..., 0], q[..., 1]
    cr = x * yn - xn * y
    if not moments:
        return CellSums(a=cr / 2)
    return CellSums(
        a=cr / 2,
        sx=(x + xn) * cr / 6,
        sy=(y + yn) * cr / 6,
        ixx=(x * x + x * xn + xn * xn) * cr / 12,
        ixy=(x * yn + 2 * x * y + 2 * xn * yn + xn * y) * cr / 24,
        iyy=(y * y + y * yn + yn * yn) * cr / 12,
    )


def reference_points(state: TissueState, pos: Positions | None = None) -> Float[Array, "C 2"]:
    """``(C, 2)`` reference point of each cell (its first ring node)."""
    pos = state.data.pos if pos is None else pos
    return pos[state.graph.cell_ref]


def cell_sums(state: TissueState, pos: Positions | None = None,
              ref: Float[AnyArray, "C 2"] | None = None, moments: bool = False) -> CellSums:
    """Per-cell Green's sums ``(C,)`` each; padded cells get zeros."""
    pos = state.data.pos if pos is None else pos
    ref = reference_points(state, pos) if ref is None else ref
    C = state.graph.cell_mask.shape[0]
    r = ref[state.graph.he_cell]
    p = pos[state.graph.he_node] - r
    q = pos[state.graph.he_next] - r
    es = edge_sums(p, q, moments)
    m = state.graph.he_mask
    return CellSums(
        *[
            None if v is None else jax.ops.segment_sum(jnp.where(m, v, 0.0), state.graph.he_cell, C)
            for v in es
        ]
    )


def central_moments(s: CellSums):
    """Central second moments ``(mxx, mxy, myy)`` from sums (safe on padded zero-area cells)."""
    ok = s.a != 0
    a = jnp.where(ok, s.a, 1.0)
    cx, cy = s.sx / a, s.sy / a
    mxx = jnp.where(ok, s.ixx - a * cx * cx, 0.0)
    mxy = jnp.where(ok, s.ixy - a * cx * cy, 0.0)
    myy = jnp.where(ok, s.iyy - a * cy * cy, 0.0)
    return mxx, mxy, myy


def length_from_sums(s: CellSums) -> Float[Array, "*n"]:
    """Cell length ``e = 4 sqrt(lambda_max / a)`` (the major axis for an ellipse)."""
    mxx, mxy, myy = central_moments(s)
    lam, _, _ = long_axis(mxx, mxy, myy, xp=jnp)
    ok = (s.a > 0) & (lam > 0)
    ratio = jnp.where(ok, lam / jnp.where(ok, s.a, 1.0), 1.0)
    return jnp.where(ok, 4 * jnp.sqrt(ratio), 0.0)


def cell_areas(state: TissueState, pos: Positions | None = None) -> Float[Array, " C"]:
    """``(C,)`` cell areas."""
    return cell_sums(state, pos).a


def cell_centroids(state: TissueState, pos: Positions | None = None) -> Float[Array, "C 2"]:
    """``(C, 2)`` centroids (zeros for padded cells)."""
    pos = state.data.pos if pos is None else pos
    ref = reference_points(state, pos)
    s = cell_sums(state, pos, ref, moments=True)
    ok = s.a != 0
    a = jnp.where(ok, s.a, 1.0)
    c = jnp.stack([s.sx / a, s.sy / a], axis=-1) + ref
    return jnp.where(ok[:, None], c, 0.0)


def cell_lengths(state: TissueState, pos: Positions | None = None) -> Float[Array, " C"]:
    """``(C,)`` cell lengths ``4 sqrt(lambda_max / a)``."""
    return length_from_sums(cell_sums(state, pos, moments=True))


def cell_axes(state: TissueState, pos: Positions | None = None
              ) -> tuple[Float[Array, " C"], Float[Array, "C 2"]]:
    """``(C,)`` largest moment eigenvalue and ``(C, 2)`` long-axis unit vectors."""
    s = cell_sums(state, pos, moments=True)
    lam, vx, vy = long_axis(*central_moments(s), xp=jnp)
    return lam, jnp.stack([vx, vy], axis=-1)


def safe_norm(v: Float[AnyArray, "*v"], axis: int = -1) -> Float[Array, "*norm"]:
    """Euclidean norm with a finite gradient at zero (double where)."""
    if axis in (-1, v.ndim - 1) and v.shape[-1] == 2:
        # per coordinate: a reduction over a trailing axis of 2 was several times slower than
        # the two products and a sum on the CPU (benchmarks/sweep.py; same value)
        n2 = v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]
    else:
        n2 = jnp.sum(v * v, axis=axis)
    ok = n2 > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def element_lengths(state: TissueState, pos: Positions | None = None) -> Float[Array, " E"]:
    """``(E,)`` length of each directed wall element (0 for padding)."""
    pos = state.data.pos if pos is None else pos
    d = pos[state.graph.he_next] - pos[state.graph.he_node]
    return jnp.where(state.graph.he_mask, safe_norm(d), 0.0)


def cell_perimeters(state: TissueState, pos: Positions | None = None) -> Float[Array, " C"]:
    """``(C,)`` cell perimeters: the sum of each cell's element lengths."""
    C = state.graph.cell_mask.shape[0]
    return jax.ops.segment_sum(element_lengths(state, pos), state.graph.he_cell, C)


def wall_lengths(state: TissueState, pos: Positions | None = None) -> Float[Array, " W"]:
    """``(W,)`` wall lengths: sum over the wall's elements, counted on side 0 only."""
    W = state.graph.wall_mask.shape[0]
    ln = jnp.where(state.graph.he_side == 0, element_lengths(state, pos), 0.0)
    return jax.ops.segment_sum(ln, state.graph.he_wall, W)
