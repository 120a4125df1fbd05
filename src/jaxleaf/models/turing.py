"""VirtualLeaf's Turing plugin: a Gierer-Meinhardt activator-inhibitor system on a static tissue
(VirtualLeaf uses a 50x50 grid file; jaxleaf generates the grid, see :func:`jaxleaf.grid`):

    dA/dt = c A^2 / H - mu A + rho0
    dH/dt = c0 A^2 - nu H + rho1

with diffusion ``D = (0.2, 4)`` per unit wall length and a no-flux outside. Initial values
``initval = (2, 0.4)`` with a small uniform random relative perturbation (``perturbation``) that
starts the pattern. Parameters: VirtualLeaf's defaults (MODEL.md).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._base import AbstractModel, param, set_chemicals


class Turing(AbstractModel):
    name = "turing"
    cell_chemicals = ("A", "H")

    D: jnp.ndarray = param((0.2, 4.0))
    c: jnp.ndarray = param(0.2)
    mu: jnp.ndarray = param(0.1)
    nu: jnp.ndarray = param(0.1)
    rho0: jnp.ndarray = param(0.01)
    rho1: jnp.ndarray = param(0.0)
    c0: jnp.ndarray = param(0.1)
    initval: jnp.ndarray = param((2.0, 0.4))
    perturbation: jnp.ndarray = param(0.01)

    def cell_dynamics(self, x, cell):
        A, H = x[:, 0], x[:, 1]
        ok = H > 0
        act = jnp.where(ok, self.c * A * A / jnp.where(ok, H, 1.0), 0.0)
        dA = act - self.mu * A + self.rho0
        dH = self.c0 * A * A - self.nu * H + self.rho1
        return jnp.stack([dA, dH], axis=1)

    def transport(self, c1, c2, w, wall):
        return self.D * (c1 - c2)

    def initial_conditions(self, tissue, seed: int = 0):
        rng = np.random.default_rng(seed)
        v = np.asarray(self.initval, float)[None, :] * (
            1 + float(self.perturbation) * rng.uniform(-1, 1, (tissue.n_cells, 2)))
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals, v)
        return tissue
