"""VirtualLeaf's Tutorial 4-5 PIN model: up-the-gradient PIN polarisation and auxin-induced PIN
on a static tissue. The chemistry of Fig. 4 without its epidermal AUX1 and with fast membrane
turnover: auxin peaks travel but leave no polarised trail (Fig. 4 itself is
:mod:`jaxleaf.models.leaf_venation`).

Chemicals: cell ``auxin`` and cytosolic ``pin`` (``P_i``), wall-side ``pin`` (``P_ij``).
- Auxin enters through ``aux_source`` walls (``leaf_tip_source`` per unit wall length) and leaves
  through ``aux_sink`` walls (``sam_efflux * c / (ka + c)``); the rest of the outside is no-flux.
- Auxin decays, ``-aux_breakdown * c`` (Tutorial 5), diffuses (``D[0]``) and is exported by PIN,
  ``J_ij = transport * P_ij * c_i / (ka + c_i)``.
- Up-the-gradient PIN polarisation: ``dP_ij/dt = k1 P_i R(c_j) / (km + P_i) - k2 P_ij``,
  ``R(c) = r c / (kr + c)``; the cytosol loses what the membranes gain.
- Auxin induces PIN: ``dP_i/dt = (pin_prod_in_epidermis at the margin, else pin_prod) * c_i
  - pin_breakdown * P_i`` (Tutorial4::CellDynamics).
Defaults are VirtualLeaf's (MODEL.md), with Tutorial 5's ``aux_breakdown``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._base import param
from ._pin import PinModel


class Venation(PinModel):
    name = "venation"

    D: jnp.ndarray = param((0.0, 0.0))
    k1: jnp.ndarray = param(1.0)
    k2: jnp.ndarray = param(0.3)
    r: jnp.ndarray = param(1.0)
    kr: jnp.ndarray = param(1.0)
    km: jnp.ndarray = param(1.0)
    ka: jnp.ndarray = param(1.0)
    transport_rate: jnp.ndarray = param(0.036)
    pin_prod: jnp.ndarray = param(0.001)
    pin_prod_in_epidermis: jnp.ndarray = param(0.1)
    pin_breakdown: jnp.ndarray = param(0.001)
    leaf_tip_source: jnp.ndarray = param(0.001)
    sam_efflux: jnp.ndarray = param(0.0)
    aux_breakdown: jnp.ndarray = param(0.005)
