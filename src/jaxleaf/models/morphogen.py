"""Fig. 3 of Merks et al. (2011), VirtualLeaf Tutorial 2: a growth-promoting morphogen from a tip
source cell.

Chemistry: the source cell produces ``dc/dt = leaf_tip_source`` (a concentration rate), the
morphogen diffuses (flux ``D[0] (c1 - c2)`` per unit wall length) and decays
(``-aux_breakdown * c``; Tutorial 2 has no decay, the paper's figure needs a gradient).
Housekeeping (the paper's rule): ``c > theta1``: expand (``A_T += cell_expansion_rate``) and
divide once ``a > rel_cell_div_threshold * base_area``; ``theta1 >= c > theta2``: expand only;
``c <= theta2``: mature (neither). Source inheritance (Tutorial 2): when the source divides, the
daughter still on the margin keeps it, one at random if both are.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, cell_centroids_host, margin_cells, param, set_chemicals


class Morphogen(AbstractModel):
    name = "morphogen"
    cell_chemicals = ("morphogen",)
    cell_fields = ("source",)

    D: jnp.ndarray = param((0.01,))
    leaf_tip_source: jnp.ndarray = param(1.0)
    aux_breakdown: jnp.ndarray = param(0.01)
    theta1: jnp.ndarray = param(0.5)
    theta2: jnp.ndarray = param(0.1)
    cell_expansion_rate: jnp.ndarray = param(5.0)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)

    def cell_dynamics(self, c, cell):
        return self.leaf_tip_source * cell.source[:, None] - self.aux_breakdown * c

    def transport(self, c1, c2, w, wall):
        return self.D[:1] * (c1 - c2)

    def zones(self, c):
        """``(C,)`` int: 2 = expand and divide, 1 = expand only, 0 = mature."""
        m = c[:, 0]
        return jnp.where(m > self.theta1, 2, jnp.where(m > self.theta2, 1, 0))

    def housekeeping(self, state, areas, base_area):
        z = self.zones(state.data.chem)
        grow = state.graph.cell_mask & (z >= 1)
        ta0 = state.data.target_area
        ta = jnp.where(grow, ta0 + self.cell_expansion_rate, ta0)
        big = areas > self.rel_cell_div_threshold * base_area
        divide = state.graph.cell_mask & (z == 2) & big
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)

    def initial_conditions(self, tissue, seed: int = 0, direction=(0.0, 1.0)):
        """Zero morphogen; the source is kept if the tissue has one, else the margin cell furthest
        along ``direction`` (the tip; cell 0 of a one-cell start)."""
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals)
        src = np.asarray(tissue.cell.get("source", np.zeros(tissue.n_cells)), float)
        if not src.any():
            cen = cell_centroids_host(tissue) @ np.asarray(direction, float)
            cen = np.where(margin_cells(tissue), cen, -np.inf)
            src = np.zeros(tissue.n_cells)
            src[int(np.argmax(cen))] = 1.0
        tissue.cell["source"] = src
        return tissue

    def on_divide(self, tissue, divisions):
        src = tissue.cell["source"]
        margin = None
        for d in divisions:
            if src[d.parent] <= 0:
                continue
            if margin is None:
                margin = margin_cells(tissue)
            p, q = d.parent, d.daughter
            mp, mq = bool(margin[p]), bool(margin[q])
            if mp and mq or not (mp or mq):
                rng = np.random.default_rng([tissue.step, p])
                keep_p = bool(rng.integers(2))
            else:
                keep_p = mp
            src[p], src[q] = (src[p], 0.0) if keep_p else (0.0, src[p])
        tissue.cell["source"] = src
