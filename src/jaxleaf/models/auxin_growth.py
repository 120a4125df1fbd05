"""Fig. 5 of Merks et al. (2011), VirtualLeaf's AuxinGrowth plugin: upstream (up-the-gradient)
auxin transport (Jonsson et al. 2006; Heisler and Jonsson 2006) driving growth.

Same chemistry as :mod:`jaxleaf.models.venation` (auxin, cytosolic PIN, membrane PIN; PIN
polarises toward the neighbour with more auxin and pumps auxin there), with auxin produced along
the tissue perimeter: every margin wall is an ``aux_source`` wall injecting ``leaf_tip_source`` per
unit length (new margin walls inherit the type through divisions). Housekeeping: cells of type 0
("non-special") grow ``A_T += c / (1 + c) * cell_expansion_rate`` and divide over the short axis
at ``a > rel_cell_div_threshold * base_area``.

Defaults are AuxinGrowth's as shipped in its leaf file (auxin_growth.xml): transport 0.36, D 1e-6,
leaf_tip_source 1e-4, aux_breakdown 1e-4, expansion 10, and *no* PIN production or breakdown
(``pin_prod = pin_prod_in_epidermis = pin_breakdown = 0``; VirtualLeaf's global defaults 0.001 /
0.1 / 0.001 are not what AuxinGrowth runs with): each cell starts with a cytosolic PIN stock
``pin_initval`` (``initval[1]`` = 1). ``division_reset`` picks what a division does to the
chemicals (see :meth:`AuxinGrowth.on_divide`); the default keeps jaxleaf's "daughters keep the
concentrations", which fitting replays assume.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..mechanics.growth import Housekeeping
from ..tissue.tissue import WALL_SOURCE
from ._base import param, set_chemicals, switch
from ._pin import PinModel


class AuxinGrowth(PinModel):
    """Final; the shared PIN dynamics of :class:`PinModel` with AuxinGrowth's growth and
    division rules (module docstring)."""

    name = "auxin_growth"

    D: jnp.ndarray = param((1e-6, 0.0))
    k1: jnp.ndarray = param(1.0)
    k2: jnp.ndarray = param(0.3)
    r: jnp.ndarray = param(1.0)
    kr: jnp.ndarray = param(1.0)
    km: jnp.ndarray = param(1.0)
    ka: jnp.ndarray = param(1.0)
    transport_rate: jnp.ndarray = param(0.36)
    pin_prod: jnp.ndarray = param(0.0)
    pin_prod_in_epidermis: jnp.ndarray = param(0.0)
    pin_breakdown: jnp.ndarray = param(0.0)
    pin_initval: jnp.ndarray = param(1.0)
    leaf_tip_source: jnp.ndarray = param(1e-4)
    sam_efflux: jnp.ndarray = param(0.0)
    aux_breakdown: jnp.ndarray = param(1e-4)
    cell_expansion_rate: jnp.ndarray = param(10.0)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)
    #: what a division does to the chemicals, 0, 1 or 2 (:meth:`on_divide`); a switch
    division_reset: int = switch(0, (0, 1, 2))

    def housekeeping(self, state, areas, base_area):
        aux = state.data.chem[:, 0]
        grow = state.graph.cell_mask & (state.data.cell_type == 0)
        ta = jnp.where(grow, state.data.target_area + aux / (1 + aux) * self.cell_expansion_rate,
                       state.data.target_area)
        divide = state.graph.cell_mask & (areas > self.rel_cell_div_threshold * base_area)
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)

    def on_divide(self, tissue, divisions):
        """``division_reset`` 0 (default): daughters keep the parent's concentrations (jaxleaf's
        default; in the physical convention amounts are split by area). 1: VirtualLeaf's
        AuxinGrowth as shipped: the dividing cell's auxin is set to 0 (CellHouseKeeping) and both
        daughters get a fresh cytosolic PIN stock ``pin_initval`` (OnDivide). 2: AuxinGrowth's
        OnDivide without the reset: auxin shared by area (the amount is conserved in the
        virtualleaf convention, where cell values are amounts; in the physical convention mode 0
        already conserves amounts, so 2 would halve them) and a fresh PIN stock."""
        mode = self.division_reset
        if mode == 0 or not divisions:
            return
        areas = tissue.areas() if mode == 2 else None
        for d in divisions:
            p, q = d.parent, d.daughter
            if mode == 1:
                tissue.chem[p, 0] = tissue.chem[q, 0] = 0.0
            else:
                tot = areas[p] + areas[q]
                for i in (p, q):
                    tissue.chem[i, 0] *= areas[i] / tot
            tissue.chem[p, 1] = tissue.chem[q, 1] = float(self.pin_initval)

    def initial_conditions(self, tissue, seed: int = 0):
        """No auxin, a cytosolic PIN stock ``pin_initval`` per cell (VirtualLeaf's ``initval``), no
        membrane PIN; every margin wall becomes an aux_source wall (perimeter production)."""
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals,
                      values=(0.0, float(self.pin_initval)))
        for k in tissue.topology.wall_keys:
            if k[1] == -1:
                tissue.wall_type[k] = WALL_SOURCE
        return tissue
