"""Diffusion with first-order decay, no sources: the simplest closed system (tests, baselines).

``dc/dt = -aux_breakdown * c``; flux across a wall per unit length ``D (c1 - c2)``
(VirtualLeaf's Tutorial 2 CelltoCellTransport without the source).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._base import AbstractModel, param


class Diffusion(AbstractModel):
    """One diffusing chemical ``c``; ``D`` is VirtualLeaf's D array (``D[0]`` used)."""

    name = "diffusion"
    cell_chemicals = ("c",)

    D: jnp.ndarray = param((0.01,))
    aux_breakdown: jnp.ndarray = param(0.0)

    def cell_dynamics(self, c, cell):
        return -self.aux_breakdown * c

    def transport(self, c1, c2, w, wall):
        return self.D[:1] * (c1 - c2)
