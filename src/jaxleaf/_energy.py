"""The VirtualLeaf Hamiltonian as small composable terms (Merks et al. 2011, Eq. 1).

    H = lambda_A sum_c (a_c - A_T,c)^2                      (AreaTerm)
      + lambda_M sum_c sum_{e in c} w_e (l_e - L_T)^2       (WallSprings; internal elements appear
                                                             once per cell, i.e. twice in all)
      + sum_c lambda_E,c (e_c - E_c)^2                      (CellLength; e = 4 sqrt(lambda_max / a))

Each term gives its full energy over a padded state and the exact change ``dH`` of moving one
corner of one cell (the Metropolis kernel sums corner changes per node). ``w_e`` is
``rel_perimeter_stiffness`` for elements on the outline and 1 otherwise. A scene builds a
:class:`Hamiltonian` holding only the terms it enables: a term not enabled is not traced, so it
is not in the compiled program.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ._geometry import CellSums, cell_sums, element_lengths, length_from_sums, safe_norm
from ._state import TissueState


class MechParams(eqx.Module):
    """Mechanical parameters (traced scalars, so changing them never recompiles).

    VirtualLeaf names: lambda_A is fixed to 1 there; ``lambda_length`` is lambda_M;
    ``edge_rest_length`` is L_T (3.09017); ``T`` temperature; ``mc_stepsize`` the proposal size.
    """

    lambda_area: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1.0)
    lambda_length: jnp.ndarray = eqx.field(converter=jnp.asarray, default=100.0)
    edge_rest_length: jnp.ndarray = eqx.field(converter=jnp.asarray, default=3.09017)
    rel_perimeter_stiffness: jnp.ndarray = eqx.field(converter=jnp.asarray, default=2.0)
    T: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1.0)
    mc_stepsize: jnp.ndarray = eqx.field(converter=jnp.asarray, default=0.4)
    energy_threshold: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1000.0)


class Corner(NamedTuple):
    """One proposed corner move: node x -> x_new in cell ``cell`` between ``xp`` and ``xn``.

    Shapes are broadcast batch shapes (e.g. ``(S, D)`` for S nodes of D corners each); points
    ``(..., 2)`` are relative to the cell's reference point. ``sums`` are the cell's current sums,
    ``dsums`` their change under the move, ``w_prev``/``w_next`` the stiffness weights of the
    elements ``xp -> x`` and ``x -> xn``.
    """

    x: jnp.ndarray
    x_new: jnp.ndarray
    xp: jnp.ndarray
    xn: jnp.ndarray
    cell: jnp.ndarray
    sums: CellSums
    dsums: CellSums
    w_prev: jnp.ndarray
    w_next: jnp.ndarray


class AreaTerm(eqx.Module):
    """``lambda_A (a - A_T)^2`` per cell."""

    needs_moments = False

    def full(self, state: TissueState, params: MechParams, sums: CellSums, pos) -> jnp.ndarray:
        d = sums.a - state.target_area
        return params.lambda_area * jnp.sum(jnp.where(state.cell_mask, d * d, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        at = state.target_area[k.cell]
        d0 = k.sums.a - at
        d1 = d0 + k.dsums.a
        return params.lambda_area * (d1 * d1 - d0 * d0)


class WallSprings(eqx.Module):
    """``lambda_M w_e (l_e - L_T)^2`` per directed element."""

    needs_moments = False

    def full(self, state, params, sums, pos) -> jnp.ndarray:
        ln = element_lengths(state, pos)
        w = jnp.where(state.he_margin, params.rel_perimeter_stiffness, 1.0)
        d = ln - params.edge_rest_length
        return params.lambda_length * jnp.sum(jnp.where(state.he_mask, w * d * d, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        L = params.edge_rest_length

        def e(a, b):
            d = safe_norm(b - a) - L
            return d * d

        dp = e(k.xp, k.x_new) - e(k.xp, k.x)
        dn = e(k.x_new, k.xn) - e(k.x, k.xn)
        return params.lambda_length * (k.w_prev * dp + k.w_next * dn)


class CellLength(eqx.Module):
    """``lambda_E (e - E)^2`` per cell, with per-cell ``lambda_length`` and ``target_length``."""

    needs_moments = True

    def full(self, state, params, sums, pos) -> jnp.ndarray:
        e = length_from_sums(sums)
        d = e - state.target_length
        return jnp.sum(jnp.where(state.cell_mask, state.lambda_length * d * d, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        new = CellSums(*[s + ds for s, ds in zip(k.sums, k.dsums)])
        E = state.target_length[k.cell]
        d0 = length_from_sums(k.sums) - E
        d1 = length_from_sums(new) - E
        return state.lambda_length[k.cell] * (d1 * d1 - d0 * d0)


TERMS = {"area": AreaTerm, "wall_springs": WallSprings, "cell_length": CellLength}


class Hamiltonian(eqx.Module):
    """The enabled energy terms (static structure: which terms exist is fixed at trace time)."""

    terms: tuple = eqx.field(static=True)

    @classmethod
    def from_names(cls, names) -> Hamiltonian:
        unknown = [n for n in names if n not in TERMS]
        if unknown:
            raise ValueError(f"unknown energy term {unknown[0]!r}; allowed: {sorted(TERMS)}")
        return cls(terms=tuple(TERMS[n]() for n in TERMS if n in names))

    @property
    def needs_moments(self) -> bool:
        return any(t.needs_moments for t in self.terms)

    def energy(self, state: TissueState, params: MechParams, pos=None) -> jnp.ndarray:
        """Total energy of the state (scalar)."""
        pos = state.pos if pos is None else pos
        sums = cell_sums(state, pos, moments=self.needs_moments)
        return sum((t.full(state, params, sums, pos) for t in self.terms), jnp.zeros((), pos.dtype))

    def corner_dH(self, state, params, k: Corner) -> jnp.ndarray:
        return sum((t.corner(state, params, k) for t in self.terms), jnp.zeros_like(k.x[..., 0]))
