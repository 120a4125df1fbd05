"""Fig. 4 of Merks et al. (2011): the leaf venation model of Merks et al. (2007), as VirtualLeaf
1.0 ships it in its "leaf" plugin (``src/build_models/leafplugin.cpp``), on a static tissue.

Cell chemicals ``(auxin, pin, aux1, van3)`` (VirtualLeaf's order), wall-side chemical ``pin``
(``P_ij``, an amount on cell i's membrane facing j). What it adds to the Tutorial 4-5 chemistry of
:mod:`jaxleaf.models.venation`:

- AUX1 import: auxin also moves i -> j at ``aux1transport * X_j * a_i / (kaux1 + a_i)`` per wall,
  ``X_j`` the AUX1 level of the *receiving* cell; auxin induces AUX1 in the epidermis,
  ``dX/dt = (aux1prod at the margin, else aux1prodmeso) * a / (1 + kap a) - aux1decay X``, so
  auxin collects along the leaf edge before it enters the blade (Fig. 4A).
- PIN membrane turnover slow against insertion (``k2`` 1e-7 in the shipped parameters): a
  membrane keeps the PIN it inserted while facing the passing peak, so the wave leaves a trail of
  polarised cells (Fig. 4B-C).
- VAN3, a bistable marker of cells the wave has passed:
  ``dV/dt = van3prod a - van3autokat V + V^2 / (1 + van3sat V^2)`` (off below ``a`` ~ 25 with the
  shipped values, and it stays on).
- aux_sink walls drain ``sam_efflux a / (ka + a)`` and draw PIN as if the outside held
  ``sam_auxin`` (VirtualLeaf's shoot-apical-meristem sink).
- PIN turnover, which Tutorials 4-5 do not have: auxin induces PIN,
  ``dP_i/dt = (pin_prod_in_epidermis at the margin, else pin_prod) a - pin_breakdown P_i``.

Everything else is :mod:`jaxleaf.models._pin`: up-the-gradient insertion
``dP_ij/dt = k1 P_i R(a_j) / (km + P_i) - k2 P_ij``, ``R(a) = r a / (kr + a)``, PIN export
``transport P_ij a_i / (ka + a_i)``, source walls injecting ``leaf_tip_source`` per unit
length, no auxin decay (``aux_cons`` 0).

Defaults are the parameters of VirtualLeaf's ``one_acc_point_van3.xml`` (the leaf file of this
model with a single auxin convergence point): ``k1`` 2e-4, ``k2`` 1e-7, ``r`` 500, ``kr`` 100,
``km`` 100, ``transport`` 0.08, ``aux1transport`` 0.003, ``pin_prod`` 1e-5 (1e-4 in the epidermis),
``pin_breakdown`` 1e-8, ``aux1prod`` 1e-4, ``aux1decay`` 1e-5, ``kap`` 0.1, ``leaf_tip_source``
1e-5, ``sam_efflux`` 1, ``sam_auxin`` 10, ``van3prod`` 1e-4, ``D`` (one value per cell chemical,
as VirtualLeaf diffuses each) ``(1e-6, 0, 0, 0)``, run with ``rd_dt`` 100.

Left out on purpose: VirtualLeaf's ``k2van3`` (it raises the cytosol's PIN return rate in VAN3
cells without lowering the membranes' loss, which breaks PIN conservation unless ``k2van3 = k2``,
as in the shipped file) and the plugin's growth rule (the Fig. 4 tissue is static).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._base import AbstractModel, WallRates, param
from ._pin import auxin_boundary, pin_initial_conditions, pin_rates


class LeafVenation(AbstractModel):
    """Final; the PIN rules of :mod:`._pin` with the additions above (module docstring)."""

    name = "leaf_venation"
    cell_chemicals = ("auxin", "pin", "aux1", "van3")
    wall_chemicals = ("pin",)

    D: jnp.ndarray = param((1e-6, 0.0, 0.0, 0.0))
    k1: jnp.ndarray = param(2e-4)
    k2: jnp.ndarray = param(1e-7)
    r: jnp.ndarray = param(500.0)
    kr: jnp.ndarray = param(100.0)
    km: jnp.ndarray = param(100.0)
    ka: jnp.ndarray = param(1.0)
    transport_rate: jnp.ndarray = param(0.08)
    pin_prod: jnp.ndarray = param(1e-5)
    pin_prod_in_epidermis: jnp.ndarray = param(1e-4)
    pin_breakdown: jnp.ndarray = param(1e-8)
    aux1transport: jnp.ndarray = param(0.003)
    kaux1: jnp.ndarray = param(1.0)
    aux1prod: jnp.ndarray = param(1e-4)
    aux1prodmeso: jnp.ndarray = param(0.0)
    aux1decay: jnp.ndarray = param(1e-5)
    kap: jnp.ndarray = param(0.1)
    van3prod: jnp.ndarray = param(1e-4)
    van3autokat: jnp.ndarray = param(0.1)
    van3sat: jnp.ndarray = param(10.0)
    aux_cons: jnp.ndarray = param(0.0)
    leaf_tip_source: jnp.ndarray = param(1e-5)
    sam_efflux: jnp.ndarray = param(1.0)
    sam_auxin: jnp.ndarray = param(10.0)

    def cell_dynamics(self, c, cell):
        a, p, x, v = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
        epi = cell.boundary
        dp = jnp.where(epi, self.pin_prod_in_epidermis, self.pin_prod) * a - self.pin_breakdown * p
        dx = (jnp.where(epi, self.aux1prod, self.aux1prodmeso) * a / (1 + self.kap * a)
              - self.aux1decay * x)
        dv = self.van3prod * a - self.van3autokat * v + v * v / (1 + self.van3sat * v * v)
        return jnp.stack([jnp.full_like(a, self.aux_cons), dp, dx, dv], axis=1)

    def transport(self, c1, c2, w, wall):
        a1, a2 = c1[:, 0], c2[:, 0]
        j12 = (self.transport_rate * w[:, 0, 0] * a1 / (self.ka + a1)
               + self.aux1transport * c2[:, 2] * a1 / (self.kaux1 + a1))
        j21 = (self.transport_rate * w[:, 1, 0] * a2 / (self.ka + a2)
               + self.aux1transport * c1[:, 2] * a2 / (self.kaux1 + a2))
        passive = self.D * (c1 - c2)  # VirtualLeaf diffuses every chemical with its D
        return passive.at[:, 0].add((j12 - j21) * wall.inv_length)

    def wall_dynamics(self, c1, c2, w, wall) -> WallRates:
        # On an aux_sink wall the outside counts as holding sam_auxin, so PIN polarises toward
        # the sink; other margin walls face no auxin and only lose PIN.
        return pin_rates(self, c1, c2, w, wall, outside_auxin=self.sam_auxin * wall.sink)

    def boundary_flux(self, c1, w, wall):
        return auxin_boundary(self, c1, wall)

    def initial_conditions(self, tissue, seed: int = 0, n_source_walls: int = 2,
                           direction=(0.0, 1.0), sink_walls: int = 0):
        """:func:`~jaxleaf.models._pin.pin_initial_conditions`: no chemicals, source walls at
        the tip if the tissue has none."""
        return pin_initial_conditions(self, tissue, n_source_walls, direction, sink_walls)
