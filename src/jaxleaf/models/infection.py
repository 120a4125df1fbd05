"""VirtualLeaf2021's Infection plugin (``src/Models/Infection/Infection.cpp``, ``ModelID``
"Infection"): a fungal cell makes a pathogenic chemical that spreads into the tissue and
weakens the walls of the cells it reaches. Its leaf file is ``data/leaves/pathogen_infection.xml``
(``DefaultLeafML``): 47 cells, 10 of type 0 (xylem, in ``SetCellColor``), 36 of type 1
(procambium) and one of type 2, the fungus (cell 42, on the margin), every chemical 0.

Chemicals (``NChem`` 2): cell chemical 0, the pathogen ``p``; chemical 1 is declared but no rule
uses it. No wall chemicals (``WallDynamics`` is empty), no ``OnDivide`` rule.

``CellDynamics`` (per cell, ``(C,)``): the fungus (type 2) makes ``dp/dt = production`` (0.1;
"the fungi is assumed to have a constant chemical level"), every other cell degrades it,
``dp/dt = -decay p`` (0.001).

``CelltoCellTransport`` (per wall between cells 1 and 2 of areas ``A1``, ``A2``; VirtualLeaf's
``getLengthAndStiffness``): ``length = 1 + sum_1 l_e`` and ``stiffness = (1 + sum_1 s_e l_e +
sum_2 s_e l_e) / (2 length)``, the sums over the wall elements of cell 1 (``sum_1``) and of
cell 2 along the wall (``l_e`` the element's length, ``s_e`` its stiffness: the counters start
at 1.0 in the C++); ``D = diffusion / stiffness`` if ``stiffness > stiffness_cutoff`` (0.001),
else ``D = diffusion`` (1e-5), so a **softer wall lets more pathogen through**; ``phi = length D
(p2 - p1)``, and ``dp1 += A2 / (A1 + A2) phi``, ``dp2 -= A1 / (A1 + A2) phi``. Those changes
conserve the amount ``A1 p1 + A2 p2``: jaxleaf's physical convention with a flux of amount
``A1 A2 / (A1 + A2) phi`` (use ``convention = "physical"`` and ``dilution = false``: the plugin's
values are not diluted by growth). A wall element without a stiffness (NaN, as every element
until the first housekeeping) makes the stiffness NaN, and ``NaN > 0.001`` is false in C++: such
a wall has ``D = diffusion``; jaxleaf does the same (:attr:`WallView.stiffness_length` is NaN
there).

The outside: VirtualLeaf calls ``CelltoCellTransport`` on margin walls too, with the boundary
polygon on the other side (src/GUI/mesh.cpp ``Mesh::Derivatives``; its own change goes to a
dummy). The boundary polygon holds pathogen 0 (it has no ``CellDynamics``), its wall elements
have no stiffness (the file gives them ``nan``; the plugin's ``CellHouseKeeping`` runs on cells
only, src/GUI/mesh.h ``DoCellHouseKeeping``; a node insertion copies the split element's value,
src/Library/wallelementinfo.cpp ``WallElementInfo::divide``; a division leaves the boundary
polygon's elements alone, src/GUI/cell.cpp ``Cell::splittWallElementsBetween`` skips
``BoundaryPolP()``, and a new ``WallElement`` starts unset, src/Library/wallelement.h), so
``D = diffusion``, and its area is the
file's ``<boundary_polygon area>`` (114163), which VirtualLeaf never updates
(``Mesh::updateAreasOfCells`` skips the boundary polygon). So a margin cell loses ``A_bp / (A +
A_bp) length diffusion p`` per wall: with ``outside_sink = 1`` jaxleaf applies that drain
(``boundary_area`` = ``A_bp``); with 0 (the default, jaxleaf's rule) the outside is no-flux.
``configs/infection.toml`` sets 1.

``CellHouseKeeping`` (after relaxation, every step):

- device (:meth:`Infection.housekeeping`): the fungus grows, ``A_T += fungus_expansion`` (2,
  hard-coded; the file's ``cell_expansion_rate`` is not used), and divides over its short axis
  at ``area > rel_cell_div_threshold * base_area`` (2 and the file's 1000); no other cell grows
  or divides. Daughters keep the parent's type, so both halves of a fungus make pathogen.
- host (:meth:`Infection.after_housekeeping`, the engine's hook after housekeeping, before the
  divisions: it makes every step return to the host): an element without a base length (NaN)
  gets ``base_element_length`` (25); then, per cell, ``level = min(p / 0.5, 1.2)``; a cell that
  is not the fungus and has ``level > 0.1`` (``p > 0.05``) is *infected*: every wall element of
  the cell gets the stiffness ``3 - level`` (down to 1.8) and the cell's veto is lifted
  (``SetCellVeto(false)``); every other cell's elements get 3 and the veto is set. So a
  weakened wall stretches more (the ``wall_elements`` energy) and passes more pathogen.

The veto (``CellBase::SetCellVeto``, ``veto_reconfigurationling``) only gates VirtualLeaf2021's
wall-element *reconfiguration* (``Mesh::ReconfigurationWallElements`` skips vetoed cells, and
``ReconfigurationWallElement`` a vetoed neighbour): wall sliding, which jaxleaf does not have.
The hook records it as the per-cell host field ``veto`` (1.0 vetoed, 0.0 free; :data:`VETO`),
carried through divisions and snapshots, read by nothing yet.

Where jaxleaf cannot follow the plugin exactly:

- the sums of ``getLengthAndStiffness`` run over the wall's own elements on both sides (both
  give the wall's length; the ``1 +`` is per wall, and jaxleaf's walls are VirtualLeaf's for a
  file's cells: :mod:`jaxleaf.io.leafml_read` keeps them apart by wall breaks). VirtualLeaf's
  ``CellBase::LoopWallElementsOfWall`` (src/Library/cellbase.h) starts at the first node of the
  cell's node list that is an end node of the wall, stops at the next one, and always visits
  the list's closing element: for a wall that runs across the head of the list it visits the
  cell's other elements instead;
- step order: jaxleaf solves the chemistry before the housekeeping (VirtualLeaf after it; README,
  "Where jaxleaf differs"), so each solve sees the stiffness of the previous step's housekeeping
  and, on elements a yield inserted during the relaxation, the value the yield gave them (the
  hook assigns them at the end of the step);
- there is no wall sliding (above), and the wall-element mechanics have jaxleaf's
  per-element ``(1 + s_e)`` form (:mod:`jaxleaf.mechanics.energy`);
- ``SetCellColor`` mixes integer channels (``color->red()``, 0..255) with the ``setRgbF``
  fractions; jaxleaf's pictures colour by the pathogen instead.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, param, set_chemicals, switch

#: the fungus, ``c->CellType()==2``
FUNGUS = 2
#: the host per-cell field holding ``SetCellVeto`` (1.0: vetoed)
VETO = "veto"


def _safe_div(a, b):
    ok = b > 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


class Infection(AbstractModel):
    name = "infection"
    cell_chemicals = ("pathogen", "c1")

    #: ``dp/dt`` in the fungus (pathogen per unit time)
    production: jnp.ndarray = param(0.1)
    #: degradation rate elsewhere (per unit time)
    decay: jnp.ndarray = param(0.001)
    #: the wall permeability before division by the wall's stiffness (the C++'s 0.00001)
    diffusion: jnp.ndarray = param(1e-5)
    #: walls at or below this mean stiffness use ``diffusion`` undivided
    stiffness_cutoff: jnp.ndarray = param(0.001)
    #: target-area increment of the fungus per step (hard-coded 2)
    fungus_expansion: jnp.ndarray = param(2.0)
    #: the fungus divides at ``area > rel_cell_div_threshold * base_area`` (the file's 2)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)
    #: base length given to wall elements that have none (hard-coded 25)
    base_element_length: jnp.ndarray = param(25.0)
    #: the stiffness of healthy walls and of the fungus's (3)
    healthy_stiffness: jnp.ndarray = param(3.0)
    #: ``level = min(p / level_scale, level_cap)`` (0.5, 1.2); infected at ``level > threshold``
    level_scale: jnp.ndarray = param(0.5)
    level_cap: jnp.ndarray = param(1.2)
    infection_threshold: jnp.ndarray = param(0.1)
    #: 1: VirtualLeaf's boundary polygon drains margin cells; 0: no-flux outside
    outside_sink: int = switch(0)
    #: the boundary polygon's area (pathogen_infection.xml's 114163; constant in VirtualLeaf)
    boundary_area: jnp.ndarray = param(114163.0)

    # ------------------------------------------------------------------ device
    def cell_dynamics(self, c, cell):
        fungus = cell.cell_type == FUNGUS
        dp = jnp.where(fungus, self.production, -self.decay * c[:, 0])
        return jnp.zeros_like(c).at[:, 0].set(dp)

    def _permeability(self, wall):
        """``(W,)`` ``length * D`` of ``getLengthAndStiffness`` and the diffusion rule."""
        length = 1.0 + wall.length
        sl = wall.stiffness_length
        unset = ~(jnp.isfinite(sl[:, 0]) & jnp.isfinite(sl[:, 1]))
        sl = jnp.where(unset[:, None], 0.0, sl)
        stiffness = (1.0 + sl[:, 0] + sl[:, 1]) / (2.0 * length)
        soft = unset | ~(stiffness > self.stiffness_cutoff)
        d = jnp.where(soft, self.diffusion, self.diffusion / jnp.where(soft, 1.0, stiffness))
        return length * d

    def transport(self, c1, c2, w, wall):
        a1, a2 = wall.area[:, 0], wall.area[:, 1]
        harm = _safe_div(a1 * a2, a1 + a2)  # amount flux = A1 A2 / (A1 + A2) * phi
        flux = harm * self._permeability(wall) * (c1[:, 0] - c2[:, 0]) * wall.inv_length
        return jnp.zeros_like(c1).at[:, 0].set(flux)

    def boundary_flux(self, c1, w, wall):
        a = wall.area[:, 0]
        # the other side is the boundary polygon: no stiffness (D undivided), pathogen 0
        d = (1.0 + wall.length) * self.diffusion
        harm = _safe_div(a * self.boundary_area, a + self.boundary_area)
        influx = -self.outside_sink * harm * d * c1[:, 0] * wall.inv_length
        return jnp.zeros_like(c1).at[:, 0].set(influx)

    def housekeeping(self, state, areas, base_area):
        fungus = state.graph.cell_mask & (state.data.cell_type == FUNGUS)
        ta0 = state.data.target_area
        ta = jnp.where(fungus, ta0 + self.fungus_expansion, ta0)
        divide = fungus & (areas > self.rel_cell_div_threshold * base_area)
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)

    # ------------------------------------------------------------------ host
    def after_housekeeping(self, tissue) -> bool:
        """The host half of ``CellHouseKeeping``: base lengths where unset, then each cell's
        element stiffness and veto from its pathogen (module docstring)."""
        stiff, base = tissue.element_arrays()
        base = np.where(np.isnan(base), float(self.base_element_length), base)
        s, infected = cell_wall_stiffness(self, tissue.chem[:, 0], tissue.cell["cell_type"])
        stiff = s[tissue.topology.he_cell]
        tissue.set_element_arrays(stiff, base)
        tissue.cell[VETO] = np.where(infected, 0.0, 1.0)
        return True

    def initial_conditions(self, tissue, seed: int = 0):
        """Pathogen 0 everywhere (VirtualLeaf's file has 0; ``initial_conditions = false``
        reads the file's values); no cell vetoed until the first housekeeping (the C++ default,
        ``veto_reconfigurationling = false`` in src/Library/cellbase.cpp)."""
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals)
        tissue.cell.setdefault(VETO, np.zeros(tissue.n_cells))
        return tissue


def cell_wall_stiffness(model: Infection, pathogen, cell_type):
    """``(C,)`` the stiffness ``CellHouseKeeping`` gives every wall element of each cell, and
    ``(C,)`` bool, infected (``level > infection_threshold`` and not the fungus), from the
    cells' pathogen ``(C,)`` and types ``(C,)`` (numpy)."""
    p = np.asarray(pathogen, float)
    level = np.minimum(p / float(model.level_scale), float(model.level_cap))
    infected = (level > float(model.infection_threshold)) & (np.asarray(cell_type) != FUNGUS)
    s = np.where(infected, float(model.healthy_stiffness) - level, float(model.healthy_stiffness))
    return s, infected


__all__ = ["Infection", "FUNGUS", "VETO", "cell_wall_stiffness"]
