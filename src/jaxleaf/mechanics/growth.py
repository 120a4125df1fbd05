"""Housekeeping rules (VirtualLeaf's CellHouseKeeping): how target areas grow, which cells divide.

A rule is called once per growth step, after relaxation (and chemistry), on the padded state. It
returns a :class:`Housekeeping`; the simulation applies it on the host (division and yielding are
host-side topology updates). Rules are vectorised over cells and never see padding differently
from live cells: the caller masks padded cells out.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ..arrays import Array, Bool, Float, Int, Scalar
from ..tissue.packing import TissueState


class Housekeeping(NamedTuple):
    """Result of a housekeeping call (all ``(C,)``).

    target_area: new target areas. divide: cells to divide now. cell_type: new cell types.
    """

    target_area: Float[Array, " C"]
    divide: Bool[Array, " C"]
    cell_type: Int[Array, " C"]


class ConstantGrowth(eqx.Module):
    """Tutorial 1B / Fig. 2: ``A_T += cell_expansion_rate`` each step; divide when
    ``a > rel_cell_div_threshold * base_area``.

    ``growth`` and ``division`` switch the two halves off independently (division without growth
    is allowed: cells divide only if they are already big enough).
    """

    cell_expansion_rate: jnp.ndarray = eqx.field(converter=jnp.asarray, default=5.0)
    rel_cell_div_threshold: jnp.ndarray = eqx.field(converter=jnp.asarray, default=2.0)
    growth: bool = eqx.field(static=True, default=True)
    division: bool = eqx.field(static=True, default=True)

    def __call__(self, state: TissueState, areas: Float[Array, " C"],
                 base_area: Scalar) -> Housekeeping:
        ta = state.data.target_area
        if self.growth:
            ta = jnp.where(state.graph.cell_mask, ta + self.cell_expansion_rate, ta)
        if self.division:
            divide = state.graph.cell_mask & (areas > self.rel_cell_div_threshold * base_area)
        else:
            divide = jnp.zeros_like(state.graph.cell_mask)
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)
