"""VirtualLeaf's Meinhardt plugin: leaf venation by reaction-diffusion with growth (Meinhardt 1976,
"Morphogenesis of lines and nets"), four species Y (differentiation), A (activator),
H (inhibitor), S (substrate):

    dY/dt = d A - e Y + Y^2 / (1 + f Y^2)
    dA/dt = c A^2 S / H - mu A + rho0 Y
    dH/dt = c A^2 S - nu H + rho1 Y
    dS/dt = c0 - gamma S - eps Y S

with diffusion ``D = (0, 0.002, 0.018, 0.02)`` per unit wall length. The margin is a sink for A
(flux ``D[1] * A`` to a zero-concentration outside), no-flux for the others. Growth: constant
(``cell_expansion_rate``) while the tissue has fewer than ``growth_switch_cells`` (16) cells; then
cells with ``Y < 0.5`` grow by ``max(0, (1 - vessel_inh_level * S) * cell_expansion_rate)`` and
"vessel" cells (``Y >= 0.5``, given cell type 1) by ``vessel_expansion_rate``. Division at
``rel_cell_div_threshold * base_area``. Parameters: VirtualLeaf's defaults (MODEL.md).

``A^2 S / H`` is divided as written: a live cell with ``H = 0`` is an error of the solve
(:class:`jaxleaf._chemistry.ChemistryError` naming the step and the cell), never a zero rate.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._growth import Housekeeping
from ._base import AbstractModel, param, set_chemicals


class Meinhardt(AbstractModel):
    name = "meinhardt"
    cell_chemicals = ("Y", "A", "H", "S")

    D: jnp.ndarray = param((0.0, 0.002, 0.018, 0.02))
    c: jnp.ndarray = param(0.004)
    mu: jnp.ndarray = param(0.12)
    rho0: jnp.ndarray = param(0.03)
    c0: jnp.ndarray = param(0.02)
    nu: jnp.ndarray = param(0.04)
    rho1: jnp.ndarray = param(3e-4)
    d: jnp.ndarray = param(0.002)
    e: jnp.ndarray = param(0.1)
    f: jnp.ndarray = param(10.0)
    gamma: jnp.ndarray = param(0.02)
    eps: jnp.ndarray = param(0.4)
    cell_expansion_rate: jnp.ndarray = param(1.0)
    vessel_inh_level: jnp.ndarray = param(1.0)
    vessel_expansion_rate: jnp.ndarray = param(0.25)
    rel_cell_div_threshold: jnp.ndarray = param(2.0)
    growth_switch_cells: jnp.ndarray = param(16.0)
    #: initial (Y, A, H, S): the homogeneous steady state without Y; perturbed by ``perturbation``
    initval: jnp.ndarray = param((0.0, 1 / 3, 1 / 90, 1.0))
    perturbation: jnp.ndarray = param(0.01)

    def cell_dynamics(self, x, cell):
        Y, A, H, S = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
        # As VirtualLeaf (MeinhardtPlugin::CellDynamics): a plain A^2 S / H. The dynamics keep
        # H > 0 (dH/dt >= 0 at H = 0); a live cell with H = 0 makes this rate non-finite and the
        # solve fails naming the cell (no repair). Padded cells (H = 0) are masked here only so
        # that gradients through the caller's mask stay finite.
        Hs = jnp.where(cell.mask, H, 1.0)
        act = self.c * A * A * S / Hs
        dY = self.d * A - self.e * Y + Y * Y / (1 + self.f * Y * Y)
        dA = act - self.mu * A + self.rho0 * Y
        dH = self.c * A * A * S - self.nu * H + self.rho1 * Y
        dS = self.c0 - self.gamma * S - self.eps * Y * S
        return jnp.stack([dY, dA, dH, dS], axis=1)

    def transport(self, c1, c2, w, wall):
        return self.D * (c1 - c2)

    def boundary_flux(self, c1, w, wall):
        return jnp.zeros_like(c1).at[:, 1].set(-self.D[1] * c1[:, 1])

    def housekeeping(self, state, areas, base_area):
        Y, S = state.chem[:, 0], state.chem[:, 3]
        n = jnp.sum(state.cell_mask)
        vessel = Y >= 0.5
        inhibited = (1 - self.vessel_inh_level * S) * self.cell_expansion_rate
        late = jnp.where(vessel, self.vessel_expansion_rate, jnp.maximum(0.0, inhibited))
        rate = jnp.where(n < self.growth_switch_cells, self.cell_expansion_rate, late)
        ta = jnp.where(state.cell_mask, state.target_area + rate, state.target_area)
        divide = state.cell_mask & (areas > self.rel_cell_div_threshold * base_area)
        ctype = jnp.where(state.cell_mask & vessel, 1, state.cell_type)
        ctype = ctype.astype(state.cell_type.dtype)
        return Housekeeping(target_area=ta, divide=divide, cell_type=ctype)

    def initial_conditions(self, tissue, seed: int = 0):
        rng = np.random.default_rng(seed)
        v = np.asarray(self.initval, float)[None, :] * (
            1 + float(self.perturbation) * rng.uniform(-1, 1, (tissue.n_cells, 4)))
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals, v)
        return tissue
