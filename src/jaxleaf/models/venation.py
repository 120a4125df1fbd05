"""VirtualLeaf's Tutorial 5 ("5: Auxin-driven growth", ``src/TutorialCode/Tutorial5/tutorial5.cpp``
in VirtualLeaf2021) exactly, and Tutorial 4 ("4: Dynamic PIN orientation") as its special case:
up-the-gradient PIN polarisation with PIN-driven auxin transport. No PIN is made or broken down
in these tutorials: the cytosolic PIN of a cell only moves to and from its membranes.

Chemicals: cell ``auxin`` (``c``) and cytosolic ``pin`` (``P_i``), wall-side ``pin`` (``P_ij``,
the amount on cell i's membrane facing j). Per wall between cells 1 and 2 of length ``L``
(``CelltoCellTransport``), the auxin of cell 1 changes by

    L D[0] (c2 - c1) + transport P_21 c2 / (ka + c2) - transport P_12 c1 / (ka + c1)

plus ``leaf_tip_source * L`` on an ``aux_source`` wall; per cell (``CellDynamics``)
``dc/dt = -aux_breakdown * c`` and ``dP_i/dt = -sum_walls PINflux``; per membrane
(``WallDynamics``, ``PINflux``)

    dP_ij/dt = k1 P_i R(c_j) / (km + P_i) - k2 P_ij,    R(c) = r c / (kr + c),

the outside counting as a cell without auxin (VirtualLeaf's boundary polygon holds 0), so a
margin membrane only loses PIN. One deliberate difference (README, "Where jaxleaf differs"): in
VirtualLeaf the same boundary polygon is also a zero-auxin sink for the transport terms of margin
walls (``-L D[0] c`` and ``-transport P_i,out c / (ka + c)``); here the outside is no-flux unless
``outside_sink = 1``, which restores VirtualLeaf's terms. Only ``D[0]`` is used (VirtualLeaf's
D array: the tutorial does not diffuse PIN); ``aux_sink`` walls do nothing (the tutorial has no
sink). Housekeeping
(``CellHouseKeeping``): every cell grows ``A_T += c / (1 + c) * cell_expansion_rate`` and divides
at ``a > rel_cell_div_threshold * base_area``; at a division (``OnDivide``) both daughters get a
fresh cytosolic stock ``initval[1]`` and their membranes are emptied (``SetTransporters(1, 0)``
on their side of all their walls).

Tutorial 4 is the same code with no auxin breakdown (``aux_breakdown = 0``) and a division that
keeps the membranes' PIN (``reset_membrane_pin = 0``); its leaf file ``tutorial4_init.xml`` runs
``D[0]`` 1e-4 and ``initval`` (1, 1).

Defaults are the parameters of Tutorial 5's leaf file ``tutorial5_init.xml``: ``D`` (1e-6, 0),
``k1`` 1, ``k2`` 0.3, ``r`` 1, ``kr`` 1, ``km`` 1, ``ka`` 1, ``transport`` 0.36,
``leaf_tip_source`` 0.001, ``aux_breakdown`` 0.005, ``initval`` (0, 1), ``cell_expansion_rate``
10, ``rel_cell_div_threshold`` 2 (and ``rd_dt`` 10 for the Chemistry). The right-hand side is
tested against these equations evaluated by hand on a 4-cell tissue (tests/models/test_models.py).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, WallRates, param, set_chemicals, switch
from ._pin import pin_initial_conditions, pin_rates


class Venation(AbstractModel):
    """Final; Tutorial 5's rules (module docstring), from the functions of :mod:`._pin`."""

    name = "venation"
    cell_chemicals = ("auxin", "pin")
    wall_chemicals = ("pin",)

    D: jnp.ndarray = param((1e-6, 0.0))
    k1: jnp.ndarray = param(1.0)
    k2: jnp.ndarray = param(0.3)
    r: jnp.ndarray = param(1.0)
    kr: jnp.ndarray = param(1.0)
    km: jnp.ndarray = param(1.0)
    ka: jnp.ndarray = param(1.0)
    transport_rate: jnp.ndarray = param(0.36)
    leaf_tip_source: jnp.ndarray = param(0.001)
    aux_breakdown: jnp.ndarray = param(0.005)
    #: VirtualLeaf's initval: (auxin, cytosolic PIN) at the start and PIN of new daughters
    initval: jnp.ndarray = param((0.0, 1.0))
    cell_expansion_rate: jnp.ndarray = param(10.0)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)
    #: 1: Tutorial 5 (a division empties the daughters' membranes); 0: Tutorial 4 (keeps them)
    reset_membrane_pin: int = switch(1)
    #: 0: no-flux outside (jaxleaf's rule); 1: VirtualLeaf's zero-auxin outside (see docstring)
    outside_sink: int = switch(0)

    def cell_dynamics(self, c, cell):
        return jnp.zeros_like(c).at[:, 0].set(-self.aux_breakdown * c[:, 0])

    def transport(self, c1, c2, w, wall):
        a1, a2 = c1[:, 0], c2[:, 0]
        j12 = self.transport_rate * w[:, 0, 0] * a1 / (self.ka + a1)
        j21 = self.transport_rate * w[:, 1, 0] * a2 / (self.ka + a2)
        # per unit length (the framework multiplies by L): the active flux is per wall
        aux = self.D[0] * (a1 - a2) + (j12 - j21) * wall.inv_length
        return jnp.zeros_like(c1).at[:, 0].set(aux)

    def boundary_flux(self, c1, w, wall):
        a = c1[:, 0]
        src = self.leaf_tip_source * wall.source
        # VirtualLeaf's outside (opt-in): a zero-auxin cell that diffusion and the margin
        # membranes' PIN drain into (CelltoCellTransport on a boundary-polygon wall)
        out = self.outside_sink * (self.D[0] * a
                                   + self.transport_rate * w[:, 0, 0] * a / (self.ka + a)
                                   * wall.inv_length)
        return jnp.zeros_like(c1).at[:, 0].set(src - out)

    def wall_dynamics(self, c1, c2, w, wall) -> WallRates:
        return pin_rates(self, c1, c2, w, wall)

    def housekeeping(self, state, areas, base_area):
        aux = state.data.chem[:, 0]
        ta = jnp.where(state.graph.cell_mask,
                       state.data.target_area + aux / (1 + aux) * self.cell_expansion_rate,
                       state.data.target_area)
        divide = state.graph.cell_mask & (areas > self.rel_cell_div_threshold * base_area)
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)

    def on_divide(self, tissue, divisions):
        """Tutorial 5's OnDivide: both daughters get ``initval[1]`` cytosolic PIN and (with
        ``reset_membrane_pin``) no PIN on their side of any of their walls."""
        if not divisions:
            return
        cells = set()
        for d in divisions:
            tissue.chem[[d.parent, d.daughter], 1] = float(self.initval[1])
            cells.update((d.parent, d.daughter))
        if self.reset_membrane_pin:
            for k, v in tissue.wall_state.items():
                for side in (0, 1):
                    if k[side] in cells:
                        v[side, 0] = 0.0

    def initial_conditions(self, tissue, seed: int = 0, n_source_walls: int = 2,
                           direction=(0.0, 1.0)):
        """``initval`` in every cell, empty membranes; a tissue without source walls gets
        ``n_source_walls`` aux_source walls at its tip
        (:func:`~jaxleaf.models._pin.pin_initial_conditions`)."""
        pin_initial_conditions(self, tissue, n_source_walls=n_source_walls, direction=direction)
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals,
                      values=tuple(float(x) for x in self.initval[:2]))
        return tissue
