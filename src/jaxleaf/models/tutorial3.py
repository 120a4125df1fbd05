"""VirtualLeaf2021's Tutorial 3 plugin (``src/Models/Tutorial3/tutorial3.cpp``, "3: Directed
phytohormone transport"): a growth hormone moved by diffusion and by fixed efflux carriers,
made by a source cell, driving growth.

Chemicals (``NChem`` 2): cell chemical 0, the hormone ``c``; chemical 1 is declared but no rule
uses it. VirtualLeaf stores ``NChem`` transporters on each side of every wall; the plugin reads
transporter 1 (``Transporters1(1)``, ``Transporters2(1)``) and never changes it
(``WallDynamics`` is empty), so the carriers are the leaf file's. Rules, per wall of length
``L`` between cells 1 and 2 (``CelltoCellTransport``), the change of cell 1's hormone:

    L D[0] (c2 - c1) + transport T_21 c2 / (ka + c2) - transport T_12 c1 / (ka + c1)

(``T_12``: transporter 1 on cell 1's side; the active terms are per wall, not per length), and
cell 2 the opposite. ``CellDynamics``: a cell of type 1 (the source) makes ``dc/dt =
leaf_tip_source``. ``CellHouseKeeping``: while the tissue is one cell it grows ``A_T +=
cell_expansion_rate``, afterwards every cell ``A_T += c * cell_expansion_rate``; a cell divides
at ``Area() > rel_cell_div_threshold * BaseArea()``. ``OnDivide(parent_info, daughter1,
daughter2)`` (VirtualLeaf passes the new cell as ``daughter1``, the parent's slot as
``daughter2``: src/GUI/cell.cpp ``Cell::Divide``): at the first division (``NCells() == 2``)
``daughter1`` becomes type 1 and ``daughter2`` type 0; then, if ``daughter1`` is of type 1 (a
source divided; daughters keep the parent's type), the source is the daughter at the tissue
perimeter (``AtBoundaryP``), a random one of the two when both are (``QRandomGenerator``'s
``bounded(2)``: here NumPy's generator seeded by ``division_seed``, the step and the new cell).
So the first division already picks the source at random, and the source stays on the margin.
``SetCellColor``: grey ``1 - c / (1 + c)``, white where there is no hormone and darker with
more (the plugin's comment, "white: high concentration", says the opposite of its formula).

The plugin's leaf file is VirtualLeaf's ``tutorial3_init.xml`` (its ``DefaultLeafML``): the
293-cell leaf of Fig. 4, every cell of type 0 with ``c = 1``, and transporter 1 on the walls
from an earlier auxin-flux run. With no type-1 cell and ``NCells() > 2`` there, the source and
its inheritance never act: the file's carriers redistribute the hormone and growth follows it.

Boundary: VirtualLeaf calls ``CelltoCellTransport`` on margin walls too, with the boundary
polygon (chemical 0) on the other side (src/GUI/mesh.cpp ``Mesh::Derivatives``: the outside's
own change goes to a dummy), so the margin drains ``L D[0] c + transport T_1,out c / (ka + c)``.
jaxleaf's outside is no-flux unless ``outside_sink = 1``, which restores that drain (as
:class:`~jaxleaf.models.Venation`); the scene ``configs/tutorial3.toml`` sets it. Use
``convention = "virtualleaf"`` for the plugin's units (cell values change by the wall fluxes
directly, not divided by area).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
from ._base import AbstractModel, margin_cells, param, set_chemicals, switch

#: the source cell type (``SetCellType(1)``)
SOURCE = 1


class Tutorial3(AbstractModel):
    name = "tutorial3"
    cell_chemicals = ("hormone", "c1")
    #: VirtualLeaf's transporters 0 and 1 per membrane; the plugin uses 1
    wall_chemicals = ("tr0", "carrier")

    D: jnp.ndarray = param((1e-4, 0.0))
    transport_rate: jnp.ndarray = param(0.36)
    ka: jnp.ndarray = param(1.0)
    leaf_tip_source: jnp.ndarray = param(0.001)
    cell_expansion_rate: jnp.ndarray = param(10.0)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)
    #: VirtualLeaf's initval (hormone, c1) for :meth:`initial_conditions`
    initval: jnp.ndarray = param((1.0, 0.0))
    #: 0: no-flux outside (jaxleaf's rule); 1: VirtualLeaf's zero-hormone boundary polygon
    outside_sink: int = switch(0)
    #: seed of OnDivide's coin when both daughters of a source are at the perimeter
    division_seed: jnp.ndarray = param(1.0)

    def cell_dynamics(self, c, cell):
        prod = jnp.where(cell.cell_type == SOURCE, self.leaf_tip_source, 0.0)
        return jnp.zeros_like(c).at[:, 0].set(prod)

    def _active(self, a, t, wall):
        """Efflux ``transport T a / (ka + a)`` per wall, as a flux per unit length."""
        return self.transport_rate * t * a / (self.ka + a) * wall.inv_length

    def transport(self, c1, c2, w, wall):
        a1, a2 = c1[:, 0], c2[:, 0]
        flux = (self.D[0] * (a1 - a2) + self._active(a1, w[:, 0, 1], wall)
                - self._active(a2, w[:, 1, 1], wall))
        return jnp.zeros_like(c1).at[:, 0].set(flux)

    def boundary_flux(self, c1, w, wall):
        a = c1[:, 0]
        out = self.outside_sink * (self.D[0] * a + self._active(a, w[:, 0, 1], wall))
        return jnp.zeros_like(c1).at[:, 0].set(-out)

    def housekeeping(self, state, areas, base_area):
        live = state.graph.cell_mask
        one = jnp.sum(live) == 1
        rate = jnp.where(one, self.cell_expansion_rate,
                         state.data.chem[:, 0] * self.cell_expansion_rate)
        ta = jnp.where(live, state.data.target_area + rate, state.data.target_area)
        divide = live & (areas > self.rel_cell_div_threshold * base_area)
        return Housekeeping(target_area=ta, divide=divide, cell_type=state.data.cell_type)

    def on_divide(self, tissue, divisions):
        """The plugin's ``OnDivide`` on each division in order (module docstring); ``NCells()``
        is the count right after that division."""
        if not divisions:
            return
        ctype = tissue.cell["cell_type"]
        edge = margin_cells(tissue)
        n0 = tissue.n_cells - len(divisions)
        for i, d in enumerate(divisions):
            d1, d2 = d.daughter, d.parent
            if n0 + i + 1 == 2:
                ctype[d1], ctype[d2] = SOURCE, 0
            if ctype[d1] != SOURCE:
                continue
            if edge[d1] and edge[d2]:
                rng = np.random.default_rng([int(float(self.division_seed)), tissue.step, d1])
                first = int(rng.integers(2)) == 1
            else:
                first = bool(edge[d1])
            ctype[d1], ctype[d2] = (SOURCE, 0) if first else (0, SOURCE)

    def initial_conditions(self, tissue, seed: int = 0):
        """``initval`` in every cell, no carriers (a file's carriers: read it with
        ``chemistry.initial_conditions = false``)."""
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals,
                      values=tuple(float(x) for x in self.initval[:2]))
        return tissue


def tutorial3_grey(tissue) -> np.ndarray:
    """``(C,)`` ``SetCellColor``'s grey level ``1 - c / (1 + c)`` (1 white, 0 black)."""
    c = tissue.chem[:, 0]
    return 1.0 - c / (1.0 + c)
