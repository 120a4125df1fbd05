"""VirtualLeaf2021's Tutorial 0, 1A, 1C and 1D plugins (``src/Models/Tutorial0/tutorial0.cpp``,
``Tutorial1A/tutorial1A.cpp``, ``Tutorial1C/tutorial1C.cpp``, ``Tutorial1D/tutorial1D.cpp``):
the first steps of VirtualLeaf's tutorial. None has chemicals (``NChem`` 0), and their
``CelltoCellTransport``, ``WallDynamics``, ``CellDynamics`` and ``OnDivide`` are empty; they
differ only in ``CellHouseKeeping`` (run per live cell after relaxation) and ``SetCellColor``.
(Tutorial 1B, growth and division, is :class:`jaxleaf.mechanics.growth.ConstantGrowth`, the
Fig. 2 scenes.)

- :class:`Tutorial0` ("0: Empty model template (does nothing)"): every rule is empty. Its
  ``DefaultLeafML`` is empty, so VirtualLeaf starts it from ``Mesh::StandardInit``
  (src/GUI/mesh.cpp: ``CircularCell(0, 0, 10, 10)``, jaxleaf's ``one_cell`` start).
- :class:`Tutorial1A` ("1A: Cell growth"): ``c->EnlargeTargetArea(par->cell_expansion_rate)``
  and nothing else: cells grow, **no cell ever divides** (the plugin has no ``Divide`` call).
- :class:`Tutorial1D` ("1D: Growth, division, coloring"): Tutorial 1B's housekeeping
  (``A_T += cell_expansion_rate``; divide when ``Area() > rel_cell_div_threshold *
  BaseArea()``) with ``SetCellColor`` blue for ``Area() / BaseArea() > 1.8``, else green
  (:func:`tutorial1d_colour`).
- :class:`Tutorial1C` ("1C: Vertical cell division"; despite the name, the code divides as 1B,
  over the short axis): 1B's housekeeping, and before it, per cell, the stiffness of the cell's
  wall elements: ``c->LoopWallElements`` (src/Library/cellbase.h) visits the elements
  ``nodes[0] -> nodes[1], ..., nodes[k-1] -> nodes[0]`` and sets the ``i``-th to ``s_i`` with
  ``s_0 = 2`` and ``s_{i+1} = s_i + 0.1`` (double accumulation, as ``(*p_stiffness) += 0.1``).
  Each element is the cell's own (``WallElementInfo::getWallElement``: the ``WallElement`` of
  the ``from`` node for that cell), jaxleaf's directed element (half-edge), so the two sides of
  a wall carry their own values. The stiffness acts through VirtualLeaf2021's wall-element
  mechanics, jaxleaf's ``wall_elements`` effect (:mod:`jaxleaf.mechanics.energy`): a stiffer
  element costs more to stretch past its base length. With the classic ``wall_springs``
  instead, the values are carried but no energy term reads them (the model cannot see which
  effects a scene enables; ``configs/tutorial1c.toml`` enables ``wall_elements``).

  When: as in VirtualLeaf, in every housekeeping. :meth:`Tutorial1C.after_housekeeping` (the
  engine's host hook after each step's housekeeping, before the divisions it flagged, as
  ``Mesh::DoCellHouseKeeping`` runs ``CellHouseKeeping`` for every cell and divides after)
  numbers every ring again, so the elements a yield inserted get their ring values at the next
  housekeeping, as in VirtualLeaf, and :meth:`Tutorial1C.initial_conditions` sets none (the
  first relaxation, VirtualLeaf's as jaxleaf's, has no stiffness: NaN, the classic springs).
  A division hands its elements' values on as :func:`jaxleaf.mechanics.topology.divide_cell`
  does (VirtualLeaf: ``Cell::splittWallElementsBetween``) until the next housekeeping
  renumbers them. The hook makes the engine return to the host after every step (a scene with
  chemistry, as ``configs/tutorial1c.toml``, does anyway).

  What still differs: a ring's first node is the file's for cells read from a file, after a
  division the one :func:`jaxleaf.mechanics.topology.divide_cell` puts first, not necessarily
  the head of VirtualLeaf's node list; and jaxleaf's step order (relaxation, housekeeping and
  divisions as VirtualLeaf, but without per-cell sequencing: all cells' housekeeping at once,
  which for this plugin, whose rules read only the cell itself, is the same).

Defaults are the parameters of the tutorials' leaf file ``tutorial1_init.xml``
(``cell_expansion_rate`` 5, ``rel_cell_div_threshold`` 2).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, param, set_chemicals

#: ``SetCellColor`` of Tutorial 1D: cells with ``Area() / BaseArea()`` above this are blue
TUTORIAL1D_BLUE_ABOVE = 1.8


class _NoChemicals(AbstractModel):
    """Abstract: ``NChem`` 0, a file's chemicals are dropped (as
    :class:`~jaxleaf.models.CellTypes`)."""

    def initial_conditions(self, tissue, seed: int = 0):
        set_chemicals(tissue, (), ())
        return tissue


def tutorial1b_housekeeping(state, areas, base_area, expansion, threshold) -> Housekeeping:
    """Tutorial 1B's ``CellHouseKeeping``: every live cell grows ``A_T += expansion``, and
    divides at ``area > threshold * base_area`` (``(C,)`` arrays; areas in area units)."""
    ta0 = state.data.target_area
    ta = jnp.where(state.graph.cell_mask, ta0 + expansion, ta0)
    divide = state.graph.cell_mask & (areas > threshold * base_area)
    return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)


class Tutorial0(_NoChemicals):
    """Tutorial 0: nothing grows, divides or changes (the default housekeeping)."""

    name = "tutorial0"


class Tutorial1A(_NoChemicals):
    """Tutorial 1A: ``A_T += cell_expansion_rate`` per live cell and step, no division."""

    name = "tutorial1a"
    cell_expansion_rate: jnp.ndarray = param(5.0)

    def housekeeping(self, state, areas, base_area):
        ta = jnp.where(state.graph.cell_mask, state.data.target_area + self.cell_expansion_rate,
                       state.data.target_area)
        return Housekeeping(target_area=ta, divide=jnp.zeros_like(state.graph.cell_mask),
                            cell_type=state.data.cell_type)


class Tutorial1D(_NoChemicals):
    """Tutorial 1D: Tutorial 1B's growth and division; colours by :func:`tutorial1d_colour`."""

    name = "tutorial1d"
    cell_expansion_rate: jnp.ndarray = param(5.0)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)

    def housekeeping(self, state, areas, base_area):
        return tutorial1b_housekeeping(state, areas, base_area, self.cell_expansion_rate,
                                       self.rel_cell_div_threshold)


def tutorial1d_colour(tissue) -> np.ndarray:
    """``(C,)`` int, Tutorial 1D's ``SetCellColor``: 1 blue (``area / base_area > 1.8``),
    0 green."""
    return (tissue.areas() / tissue.base_area > TUTORIAL1D_BLUE_ABOVE).astype(np.int32)


class Tutorial1C(AbstractModel):
    """Tutorial 1C: Tutorial 1B's growth and division, and ring-ordered element stiffness
    (:func:`tutorial1c_stiffness`) assigned in every housekeeping (module docstring). No
    chemicals."""

    name = "tutorial1c"
    cell_expansion_rate: jnp.ndarray = param(5.0)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)
    #: the first element's stiffness and the increment along the ring (hard-coded 2 and 0.1)
    stiffness_start: jnp.ndarray = param(2.0)
    stiffness_step: jnp.ndarray = param(0.1)

    def housekeeping(self, state, areas, base_area):
        return tutorial1b_housekeeping(state, areas, base_area, self.cell_expansion_rate,
                                       self.rel_cell_div_threshold)

    def set_stiffness(self, tissue) -> None:
        """Give every directed element of ``tissue`` its ring-order stiffness, keeping the
        base lengths (``Tissue.elements``)."""
        _, base = tissue.element_arrays()
        stiff = tutorial1c_stiffness(tissue, float(self.stiffness_start),
                                     float(self.stiffness_step))
        tissue.set_element_arrays(stiff, base)

    def initial_conditions(self, tissue, seed: int = 0):
        """No chemicals (``NChem`` 0); no stiffness yet (the first housekeeping sets it)."""
        set_chemicals(tissue, (), ())
        return tissue

    def after_housekeeping(self, tissue) -> bool:
        """The plugin's ``LoopWallElements`` stiffness, every housekeeping, every cell."""
        self.set_stiffness(tissue)
        return True


def _ring_values(k: int, start: float, step: float) -> np.ndarray:
    """``(k,)`` ``s_0 = start``, ``s_{i+1} = s_i + step`` accumulated in float64 one by one."""
    out = np.empty(k)
    s = start
    for i in range(k):
        out[i] = s
        s += step
    return out


def tutorial1c_stiffness(tissue, start: float = 2.0, step: float = 0.1) -> np.ndarray:
    """``(M,)`` Tutorial 1C's stiffness per directed element in half-edge order: element ``i``
    of a cell's ring (``ring[i] -> ring[i+1]``, the last one closing the ring) gets ``s_i``."""
    topo = tissue.topology
    lens = np.array([len(r) for r in tissue.cells])
    cache = {k: _ring_values(k, start, step) for k in np.unique(lens).tolist()}
    if not len(lens):
        return np.zeros(0)
    # half-edges are the rings' elements in cell and ring order (derive_topology); checked,
    # since the values are assigned by position
    if not np.array_equal(topo.he_node, np.concatenate([np.asarray(r) for r in tissue.cells])):
        raise ValueError("tutorial1c_stiffness: the topology's half-edges are not in ring order")
    return np.concatenate([cache[k] for k in lens.tolist()])


__all__ = ["Tutorial0", "Tutorial1A", "Tutorial1C", "Tutorial1D", "tutorial1b_housekeeping",
           "tutorial1c_stiffness", "tutorial1d_colour"]
