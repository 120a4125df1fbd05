"""VirtualLeaf2021's LateralRoot plugin (``src/Models/LateralRoot/lateralRoot.cpp``, "Lateral
Root Growth"): founder cells of type 3 in a static root tissue grow and divide asymmetrically.

One cell chemical, ``c0`` (the plugin's chemical 0, unnamed there; VirtualLeaf's file stores it
as ``<chem><val>``). There are no reactions, no transport and no wall chemicals
(``CellDynamics``, ``CelltoCellTransport`` and ``WallDynamics`` are empty), so ``c0`` only
changes at divisions; it is a division-state label, not a concentration.

``CellHouseKeeping`` (per live cell, ``(C,)``): a cell of type 3 is *active* when
``c0 > 0.5 or c0 < 0.001``; an active cell's target area grows by ``cell_expansion_rate`` (area
units per step) and it divides over its short axis when its area exceeds
``rel_cell_div_threshold * base_area`` (the area after this step's relaxation, as VirtualLeaf's
``c->Area()``; ``base_area`` is the file's ``<cells base_area>``). Cells of any other type never
grow or divide.

``OnDivide`` (host; VirtualLeaf calls ``OnDivide(parent_info, daughter, this)``, so its
``daughter1`` is the new cell and ``daughter2`` the parent's slot, jaxleaf's
``DivisionResult.daughter`` and ``.parent``): when the daughters are of type 3 (daughters keep
the parent's type), the one whose area centroid (``CellBase::Centroid``) has the smaller x gets
``c0 = 0.49`` (inactive: it stops growing) and the other ``c0 = 1`` (active); on equal x the
new cell is the active one, as the C++ ``if (d1.x < d2.x) ... else ...``. So a founder lays
down a file of inactive cells on its left and keeps one active tip cell on its right.

``SetCellColor``: red for an active type-3 cell, green for an inactive one, blue for the rest;
:func:`lateral_root_colour` gives that category per cell (0 blue, 1 red, 2 green). jaxleaf's
pictures colour by ``c0`` instead (the three states are the values 0, 0.49 and >= 1 here).

Mechanics: nothing in the plugin touches the mechanics beyond ``EnlargeTargetArea`` and
``Divide`` (no wall or element stiffness, no base length), so the rules are the same on any
mechanics. The scene (``configs/lateral_root.toml``) runs VirtualLeaf2021's wall elements, as
the file's ``compatibility_level`` 65535 asks (``wall_elements``, elastic_modulus 50 from the
file, elastic_limit 1.15, VirtualLeaf's per-corner rule ``virtualleaf_corner``); the file sets no
element stiffness, so only the elements the founder's divisions give a stiffness
(:mod:`jaxleaf.mechanics.division_elements`) use the element formula. VirtualLeaf's wall sliding,
which the same level switches on, jaxleaf does not have (docs/wall_sliding.md).

Deliberate differences: none in the rules. Use ``convention = "virtualleaf"`` (no dilution:
``c0`` is a label; in the physical convention growth would dilute it below the 0.5 and 0.001
thresholds).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, param, set_chemicals

#: the founder (lateral-root) cell type, ``c->CellType()==3`` in the plugin
FOUNDER_TYPE = 3
#: ``c0`` the plugin gives the left (inactive) and the right (active) daughter
LEFT_VALUE, RIGHT_VALUE = 0.49, 1.0


def active(c0, cell_type):
    """``(C,)`` bool: ``CellType()==3 && (Chemical(0) > 0.5 || Chemical(0) < 0.001)``."""
    return (cell_type == FOUNDER_TYPE) & ((c0 > 0.5) | (c0 < 0.001))


class LateralRoot(AbstractModel):
    name = "lateral_root"
    cell_chemicals = ("c0",)

    #: target-area increment of an active founder cell per step (the file's 20)
    cell_expansion_rate: jnp.ndarray = param(20.0)
    #: divide at ``area > rel_cell_div_threshold * base_area`` (the file's 2)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)

    def housekeeping(self, state, areas, base_area):
        grow = state.graph.cell_mask & active(state.data.chem[:, 0], state.data.cell_type)
        ta0 = state.data.target_area
        ta = jnp.where(grow, ta0 + self.cell_expansion_rate, ta0)
        divide = grow & (areas > self.rel_cell_div_threshold * base_area)
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)

    def on_divide(self, tissue, divisions):
        """The plugin's ``OnDivide`` on each division (see the module docstring)."""
        if not divisions:
            return
        ctype = tissue.cell["cell_type"]
        for d in divisions:
            new, old = d.daughter, d.parent
            if ctype[new] != FOUNDER_TYPE:
                continue
            x_new, x_old = (_centroid(tissue.pos[tissue.cells[i]])[0] for i in (new, old))
            left, right = (new, old) if x_new < x_old else (old, new)
            tissue.chem[left, 0] = LEFT_VALUE
            tissue.chem[right, 0] = RIGHT_VALUE

    def initial_conditions(self, tissue, seed: int = 0):
        """``c0 = 0`` everywhere (a VirtualLeaf cell without ``<chem>`` values): every type-3
        cell starts active. VirtualLeaf's own file carries its founder's value instead (the
        scene reads it with ``chemistry.initial_conditions = false``)."""
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals)
        return tissue


def _centroid(p: np.ndarray) -> np.ndarray:
    """``(2,)`` area centroid of a polygon ``p`` ``(k, 2)`` (``CellBase::Centroid``)."""
    q = np.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    a = 0.5 * cross.sum()
    return ((p + q) * cross[:, None]).sum(axis=0) / (6.0 * a)


def lateral_root_colour(tissue) -> np.ndarray:
    """``(C,)`` int, the plugin's ``SetCellColor``: 1 red (active founder), 2 green (inactive
    founder), 0 blue (any other cell). ``tissue`` carries the model's ``c0``."""
    t = np.asarray(tissue.cell["cell_type"])
    c0 = np.asarray(tissue.chem[:, 0])
    out = np.zeros(len(t), np.int32)
    founder = t == FOUNDER_TYPE
    out[founder] = 2
    out[np.asarray(active(c0, t))] = 1
    return out
