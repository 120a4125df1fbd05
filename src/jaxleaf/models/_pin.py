"""Shared PIN machinery (Tutorials 4-5, AuxinGrowth; Jonsson et al. 2006, Smith et al. 2006,
Merks et al. 2007): up-the-gradient PIN polarisation and PIN-driven active auxin export.
:func:`pin_rates` is Tutorial 4/5's ``PINflux``; the auxin-induced PIN production and breakdown of
:class:`PinModel`'s cell dynamics are *not* in the tutorials (AuxinGrowth's and the leaf plugin's
parameters ``pin_prod``, ``pin_prod_in_epidermis``, ``pin_breakdown``), so
:class:`~jaxleaf.models.Venation` (the tutorials) does not use them.

Conventions: cell chemical 0 is auxin, cell chemical 1 cytosolic PIN ``P_i``; wall chemical 0 is
membrane PIN ``P_ij`` (an amount on cell i's side of the wall facing j).
"""


import jax.numpy as jnp
import numpy as np
from equinox import AbstractVar

from ..tissue.tissue import WALL_SINK, WALL_SOURCE
from ._base import AbstractModel, WallRates, WallView, set_chemicals, set_tip_source_walls


def receptor(c, r, kr):
    """Auxin-receptor level ``R(c) = r c / (kr + c)``."""
    return r * c / (kr + c)


def pin_rates(model, c1, c2, w, wall: WallView, outside_auxin=0.0) -> WallRates:
    """``dP_ij/dt = k1 P_i R(c_j) / (km + P_i) - k2 P_ij`` on both sides of every wall; the
    cytosolic PIN of each side's cell loses exactly what its membrane gains (PIN conserved).

    VirtualLeaf computes the same rates (Tutorial4::WallDynamics and complex_PijAj). On margin
    walls the outside counts as holding ``outside_auxin`` (scalar or ``(W,)``; default none, so
    margin membranes only lose PIN; VirtualLeaf's aux_sink walls use ``sam_auxin``).
    """
    a1, a2 = c1[:, 0], jnp.where(wall.margin, outside_auxin, c2[:, 0])
    p1, p2 = c1[:, 1], c2[:, 1]
    ins1 = model.k1 * p1 * receptor(a2, model.r, model.kr) / (model.km + p1)
    ins2 = model.k1 * p2 * receptor(a1, model.r, model.kr) / (model.km + p2)
    d1 = ins1 - model.k2 * w[:, 0, 0]
    d2 = ins2 - model.k2 * w[:, 1, 0]
    membrane = jnp.stack([d1, d2], axis=1)[..., None]  # (W, 2, 1)
    cyt = jnp.zeros(c1.shape[:1] + (2, c1.shape[1]), c1.dtype)
    cyt = cyt.at[:, :, 1].set(-membrane[..., 0])
    return WallRates(membrane=membrane, cytosol=cyt)


def pin_export(model, c1, c2, w, wall: WallView):
    """Net auxin flux 1 -> 2 per unit length: diffusion ``D (c1 - c2)`` plus PIN export
    ``transport * P_12 * c1 / (ka + c1) - transport * P_21 * c2 / (ka + c2)`` (the PIN amounts are
    per wall, so the per-length flux uses ``P / L``: the total flux is VirtualLeaf's)."""
    a1, a2 = c1[:, 0], c2[:, 0]
    j12 = model.transport_rate * w[:, 0, 0] * a1 / (model.ka + a1)
    j21 = model.transport_rate * w[:, 1, 0] * a2 / (model.ka + a2)
    aux = model.D[0] * (a1 - a2) + (j12 - j21) * wall.inv_length
    pin = model.D[1] * (c1[:, 1] - c2[:, 1]) if model.D.shape[0] > 1 else jnp.zeros_like(a1)
    return jnp.stack([aux, pin], axis=1)


def auxin_boundary(model, c1, wall: WallView):
    """Source walls inject ``leaf_tip_source`` per unit length; sink walls drain
    ``sam_efflux * c / (ka + c)`` per wall (VirtualLeaf's CelltoCellTransport)."""
    a = c1[:, 0]
    src = model.leaf_tip_source * wall.source
    snk = model.sam_efflux * a / (model.ka + a) * wall.sink * wall.inv_length
    return jnp.zeros_like(c1).at[:, 0].set(src - snk)  # auxin only, any number of chemicals


def pin_cell_dynamics(model, c, cell):
    """``(C, 2)`` PinModel's cell rates: ``d auxin/dt = -aux_breakdown * auxin``, ``dP_i/dt =
    (pin_prod_in_epidermis at the margin, else pin_prod) * auxin - pin_breakdown * P_i``."""
    aux, pin = c[:, 0], c[:, 1]
    prod = jnp.where(cell.boundary, model.pin_prod_in_epidermis, model.pin_prod)
    return jnp.stack([-model.aux_breakdown * aux, prod * aux - model.pin_breakdown * pin], axis=1)


def pin_initial_conditions(model, tissue, n_source_walls: int = 2, direction=(0.0, 1.0),
                           sink_walls: int = 0):
    """No chemicals anywhere. If the tissue has no source walls yet (generated tissues;
    VirtualLeaf's leaf files may carry them), the ``n_source_walls`` margin walls furthest along
    ``direction`` (the leaf tip) become aux_source walls and ``sink_walls`` at the opposite end
    aux_sink walls. Returns ``tissue``."""
    set_chemicals(tissue, model.cell_chemicals, model.wall_chemicals)
    if not any(v == WALL_SOURCE for v in tissue.wall_type.values()):
        set_tip_source_walls(tissue, n_source_walls, direction, WALL_SOURCE)
        if sink_walls:
            set_tip_source_walls(tissue, sink_walls, -np.asarray(direction, float), WALL_SINK)
    return tissue


class PinModel(AbstractModel):
    """Abstract base of a PIN model that uses the shared dynamics as they are
    (:class:`~jaxleaf.models.AuxinGrowth`; :class:`~jaxleaf.models.Venation` and
    :class:`~jaxleaf.models.LeafVenation` write their own rules from the same functions, so they
    derive from :class:`AbstractModel`): cell chemicals ``(auxin, pin)``, wall chemical ``pin``,
    and the device hooks :func:`pin_cell_dynamics`, :func:`pin_export`, :func:`auxin_boundary`,
    :func:`pin_rates`. A final subclass declares the parameters listed below (abstract here)
    with its own defaults, and implements ``housekeeping``, ``on_divide`` and
    ``initial_conditions`` as it needs (:func:`pin_initial_conditions`: nothing yet, source walls
    at the tip).
    """

    cell_chemicals = ("auxin", "pin")
    wall_chemicals = ("pin",)

    D: AbstractVar[jnp.ndarray]
    k1: AbstractVar[jnp.ndarray]
    k2: AbstractVar[jnp.ndarray]
    r: AbstractVar[jnp.ndarray]
    kr: AbstractVar[jnp.ndarray]
    km: AbstractVar[jnp.ndarray]
    ka: AbstractVar[jnp.ndarray]
    transport_rate: AbstractVar[jnp.ndarray]
    pin_prod: AbstractVar[jnp.ndarray]
    pin_prod_in_epidermis: AbstractVar[jnp.ndarray]
    pin_breakdown: AbstractVar[jnp.ndarray]
    leaf_tip_source: AbstractVar[jnp.ndarray]
    sam_efflux: AbstractVar[jnp.ndarray]
    aux_breakdown: AbstractVar[jnp.ndarray]

    def cell_dynamics(self, c, cell):
        return pin_cell_dynamics(self, c, cell)

    def transport(self, c1, c2, w, wall):
        return pin_export(self, c1, c2, w, wall)

    def boundary_flux(self, c1, w, wall):
        return auxin_boundary(self, c1, wall)

    def wall_dynamics(self, c1, c2, w, wall) -> WallRates:
        return pin_rates(self, c1, c2, w, wall)
