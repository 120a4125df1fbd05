"""VirtualLeaf2021's MyModel plugin (``src/Models/MyModel/MyModel.cpp``, "Bubbles"): one cell at
a time swells to ten times the base area, then shrinks back and a random cell takes over.

No chemicals (``NChem`` 0); ``OnDivide``, ``CelltoCellTransport``, ``WallDynamics`` and
``CellDynamics`` are empty and nothing ever divides. ``CellHouseKeeping`` (per live cell, after
relaxation): the cell whose index is the parameter ``i1`` (the file's ``<par name="i1">``, 0 in
``smalltissue.xml``, the plugin's ``DefaultLeafML``) gets ``EnlargeTargetArea(10.)``; when its
area exceeds ``10 * BaseArea()`` its target area is set to ``BaseArea()`` and
``par->i1 = RandomNumber(CellBase::NCells())``; the loop goes on in index order, so a new
``i1`` above the old one grows in the same housekeeping (jaxleaf does not also test that
cell's area in the same step, which could pass only for a cell already above ten base areas).
VirtualLeaf's ``RandomNumber(max)`` (src/Library/random.cpp) is ``(long)(RANDOM() * max +
1)``, uniform over ``1..max``: cell 0 is never chosen again, and with probability
``1 / NCells`` the choice is ``NCells``, an index no cell has, after which no cell ever grows
again. jaxleaf keeps all three properties.
``SetCellColor``: hue ``(1 - min(area / (10 * base_area), 1)) * 60`` (yellow to red), saturation
and value 222 (:func:`bubble_hue`).

How jaxleaf carries ``par->i1`` (housekeeping only returns target areas, divisions and types,
and MyModel never divides, so no host hook runs): as the cell type. The growing cell has type
:data:`BUBBLE` (1), every other cell type 0; no cell has type 1 after a choice of ``NCells``.
The plugin reads no cell type, so this changes no rule; a tissue whose types are not all 0 is
refused by :meth:`MyModel.initial_conditions` rather than overwritten. The random draw is
JAX's: uniform ``u`` from ``fold_in(PRNGKey(bubble_seed), step)``, new ``i1 = floor(u * NCells)
+ 1`` (VirtualLeaf's stream, Knuth's subtractive generator shared with its Monte Carlo moves and
seeded from the clock for the file's ``rseed = -1``, cannot be replayed). ``NCells`` is the
number of live cells. The expansion 10 and the threshold 10 are hard-coded in the plugin; here
they are the parameters ``bubble_expansion_rate`` and ``bubble_threshold`` with those defaults.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, param, set_chemicals

#: cell type of the growing cell (VirtualLeaf's ``par->i1``)
BUBBLE = 1


def next_bubble(key, n_cells):
    """VirtualLeaf's ``RandomNumber(n_cells)``: ``floor(u * n_cells) + 1``, ``u`` uniform in
    ``[0, 1)`` from ``key``; an int in ``1..n_cells``."""
    u = jax.random.uniform(key, ())
    return jnp.floor(u * n_cells).astype(jnp.int32) + 1


class MyModel(AbstractModel):
    name = "my_model"

    #: ``EnlargeTargetArea(10.)`` of the growing cell per step (hard-coded in the plugin)
    bubble_expansion_rate: jnp.ndarray = param(10.0)
    #: the growing cell stops at ``area > bubble_threshold * base_area`` (hard-coded 10)
    bubble_threshold: jnp.ndarray = param(10.0)
    #: seed of the choices of the next growing cell (JAX's generator, see the module docstring)
    bubble_seed: jnp.ndarray = param(1.0)
    #: the first growing cell, VirtualLeaf's parameter ``i1`` (the file's 0)
    i1: jnp.ndarray = param(0.0)

    def housekeeping(self, state, areas, base_area):
        live = state.graph.cell_mask
        grow = live & (state.data.cell_type == BUBBLE)
        ta0 = state.data.target_area
        ta = jnp.where(grow, ta0 + self.bubble_expansion_rate, ta0)
        done = grow & (areas > self.bubble_threshold * base_area)
        ta = jnp.where(done, base_area, ta)
        n = jnp.sum(live).astype(jnp.int32)
        key = jax.random.fold_in(jax.random.PRNGKey(self.bubble_seed.astype(jnp.int32)),
                                 state.data.step)
        new = next_bubble(key, n)
        idx = jnp.arange(state.data.cell_type.shape[0])
        moved = jnp.where(live, jnp.where(idx == new, BUBBLE, 0), state.data.cell_type)
        switch = jnp.any(done)
        ctype = jnp.where(switch, moved, state.data.cell_type).astype(state.data.cell_type.dtype)
        # VirtualLeaf's loop visits cells in index order: a new i1 above the old one is reached
        # in the same housekeeping and grows this step too
        old = jnp.argmax(done)
        later = switch & (idx == new) & (new > old) & live
        ta = jnp.where(later, ta + self.bubble_expansion_rate, ta)
        return Housekeeping(target_area=ta, divide=jnp.zeros_like(live), cell_type=ctype)

    def initial_conditions(self, tissue, seed: int = 0):
        """No chemicals; cell ``i1`` gets type :data:`BUBBLE`. Raises ValueError when the tissue
        has a type other than 0 (the type carries ``i1``) or ``i1`` is not an integer."""
        set_chemicals(tissue, (), ())
        t = np.asarray(tissue.cell["cell_type"])
        if np.any(t != 0):
            raise ValueError(f"my_model keeps VirtualLeaf's i1 in cell_type, but the tissue has "
                             f"cell types {sorted(set(t.tolist()))}; allowed: all 0")
        i1 = float(self.i1)
        if i1 != int(i1) or i1 < 0:
            raise ValueError(f"my_model: i1 must be a cell index >= 0, got {i1:g}")
        # i1 >= the number of cells: VirtualLeaf's "no such cell", nothing grows
        t = np.zeros(tissue.n_cells, np.int32)
        if int(i1) < tissue.n_cells:
            t[int(i1)] = BUBBLE
        tissue.cell["cell_type"] = t
        return tissue


def bubble_hue(tissue) -> np.ndarray:
    """``(C,)`` ``SetCellColor``'s HSV hue in degrees: ``(1 - min(area / (10 base_area), 1))
    * 60``, cast to int as the C++ ``static_cast<int>``."""
    red = np.minimum(tissue.areas() / (10.0 * tissue.base_area), 1.0)
    return ((1.0 - red) * 60.0).astype(np.int32)


def bubble_cell(tissue) -> int | None:
    """The growing cell (``par->i1``), or ``None`` when no cell grows any more."""
    b = np.nonzero(np.asarray(tissue.cell["cell_type"]) == BUBBLE)[0]
    return int(b[0]) if b.size else None
