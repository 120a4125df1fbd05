"""VirtualLeaf's Meinhardt plugin (``src/Models/Meinhardt/meinhardt.cpp``): leaf venation by
reaction-diffusion with growth (Meinhardt 1976, "Morphogenesis of lines and nets"), four species
Y (differentiation), A (activator), H (inhibitor), S (substrate):

    dY/dt = d A - e Y + Y^2 / (1 + f Y^2)
    dA/dt = c A^2 S / H - mu A + rho0 Y
    dH/dt = c A^2 S - nu H + rho1 Y
    dS/dt = c0 - gamma S - eps Y S

(``CellDynamics``), with diffusion ``D = (0, 0.002, 0.018, 0.02)`` per unit wall length
(``CelltoCellTransport``: ``L * D * (c2 - c1)``). A wall on the margin carries no diffusion; it
is a sink for A (``-L * D[1] * A`` into the cell), no-flux for the others. No wall chemicals
(``WallDynamics`` is zero), no source cells or walls (A's only lasting source is ``rho0 Y``), and
``OnDivide`` is empty: both daughters keep the parent's values (``Cell::DivideOverAxis`` copies
them; so does jaxleaf, without dilution in VirtualLeaf's convention). One step-order difference
remains: jaxleaf solves a step's chemistry before housekeeping and divisions, VirtualLeaf after
(README, "Where jaxleaf differs"); a daughter's first solve therefore comes one step later.
The plugin adds fluxes to the cell values without dividing by area: use it with
``convention = "virtualleaf"``: in the physical convention (flux / area) its diffusion and sink
are 240-280x slower on VirtualLeaf's 16-cell start (cell areas 243-283) and A stays in the seed
cell (tests/models/test_models.py).

Growth (``CellHouseKeeping``): while the tissue has fewer than ``constituous_expansion_limit``
cells (0: always) every cell's target area grows by ``cell_expansion_rate``; then cells with
``Y < 0.5`` grow by ``max(0, (1 - vessel_inh_level * S) * cell_expansion_rate)`` and "vessel"
cells (``Y >= 0.5``) by ``vessel_expansion_rate``. Division at ``rel_cell_div_threshold *
base_area``. jaxleaf also gives vessel cells cell type 1 (VirtualLeaf leaves the type alone; the
type is only read by pictures and statistics here). Parameters: the defaults are the plugin's
file's, ``meinhardt_init.xml``.

Initial values: VirtualLeaf's experiment is its file's concentrations (``configs/meinhardt.toml``
reads them with ``chemistry.initial_conditions = false``): Y = 0, A = 0, H = 7e-215, S = 1 in
every cell but one margin cell with Y = 1, whose ``rho0 Y`` is the only lasting source of A
(A = 0 is otherwise stable). :meth:`Meinhardt.initial_conditions` is jaxleaf's own start for
generated tissues: the homogeneous steady state without Y, ``initval``, perturbed by
``perturbation``; it has no Y seed and its A decays to 0 (tests/models/test_models.py).

``A^2 S / H`` is divided as written: a live cell with ``H = 0`` is an error of the solve
(:class:`jaxleaf.chemistry.solver.ChemistryError` naming the step and the cell), never a zero rate.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mechanics.growth import Housekeeping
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
    #: constant growth below this many cells; 0: always (VirtualLeaf's ``!limit ||``)
    constituous_expansion_limit: jnp.ndarray = param(16.0)
    #: jaxleaf's start (initial_conditions): (Y, A, H, S), the steady state without Y, perturbed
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
        Y, S = state.data.chem[:, 0], state.data.chem[:, 3]
        n = jnp.sum(state.graph.cell_mask)
        vessel = Y >= 0.5
        inhibited = (1 - self.vessel_inh_level * S) * self.cell_expansion_rate
        late = jnp.where(vessel, self.vessel_expansion_rate, jnp.maximum(0.0, inhibited))
        limit = self.constituous_expansion_limit
        constant = (limit == 0) | (n < limit)
        rate = jnp.where(constant, self.cell_expansion_rate, late)
        ta = jnp.where(state.graph.cell_mask, state.data.target_area + rate, state.data.target_area)
        divide = state.graph.cell_mask & (areas > self.rel_cell_div_threshold * base_area)
        ctype = jnp.where(state.graph.cell_mask & vessel, 1, state.data.cell_type)
        ctype = ctype.astype(state.data.cell_type.dtype)
        return Housekeeping(target_area=ta, divide=divide, cell_type=ctype)

    def initial_conditions(self, tissue, seed: int = 0):
        rng = np.random.default_rng(seed)
        v = np.asarray(self.initval, float)[None, :] * (
            1 + float(self.perturbation) * rng.uniform(-1, 1, (tissue.n_cells, 4)))
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals, v)
        return tissue


def vessel_pattern(tissue, threshold: float = 0.5) -> dict:
    """Shape of the vessel cells (``Y >= threshold``; Y is chemical 0) as a graph: cells joined
    when they share a wall. Lines (a venation network) and a compact cluster differ in every
    entry:

    - ``vessels``: number of vessel cells; ``components``: sizes of the connected groups, largest
      first;
    - ``interior``: fraction of vessel cells whose neighbours are all vessel cells (0 for lines
      one or two cells wide; about half for a round cluster of 40 cells);
    - ``diameter``: the largest group's longest shortest path, in cells (n - 1 for a straight
      line of n cells, about ``1.1 sqrt(n)`` for a round cluster);
    - ``tips``: vessel cells of the largest group with exactly one vessel neighbour (2 for one
      unbranched line, more for a branching network, ~0 for a cluster).

    Host-side numpy; ``tissue`` a :class:`jaxleaf.Tissue` carrying the Meinhardt chemicals.
    """
    from collections import deque

    from ..io.stats import cell_neighbours

    ves = np.asarray(tissue.chem[:, 0]) >= threshold
    nb = cell_neighbours(tissue)
    vn = {i: [j for j in nb[i] if ves[j]] for i in np.nonzero(ves)[0].tolist()}

    def bfs(src, allowed):
        dist = {src: 0}
        q = deque([src])
        while q:
            u = q.popleft()
            for v in vn[u]:
                if v in allowed and v not in dist:
                    dist[v] = dist[u] + 1
                    q.append(v)
        return dist

    comps, seen = [], set()
    for i in vn:
        if i not in seen:
            c = set(bfs(i, vn))
            seen |= c
            comps.append(c)
    comps.sort(key=len, reverse=True)
    big = comps[0] if comps else set()
    diameter = max((max(bfs(i, big).values()) for i in big), default=0)
    n = len(vn)
    interior = sum(1 for i in vn if len(vn[i]) == len(nb[i])) / n if n else 0.0
    return dict(vessels=n, components=[len(c) for c in comps], interior=interior,
                diameter=diameter, tips=sum(1 for i in big if len(vn[i]) == 1))
