"""The growth loop: relax (device) -> chemistry (device) -> housekeeping -> topology (host).

One growth step, as in VirtualLeaf's main loop:
1. relax node positions by checkerboard Metropolis sweeps (if any energy term is enabled);
2. solve the reaction-transport system over ``rd_dt`` (if the scene has chemistry);
3. housekeeping: target-area growth and the division decision (a model or ConstantGrowth);
4. on the host: divisions over the short axis, yielding of long elements, wall remapping,
   colours for new nodes; the state is repacked only when the topology changed, into capacities
   that never shrink (so within capacity nothing recompiles).

Randomness: the key of step ``s`` is ``fold_in(PRNGKey(seed), s)``; a run restarted from a
checkpoint of step ``s`` (tissue, colours, capacity) continues bit-identically.
"""

from __future__ import annotations

import dataclasses
import functools
import time as _time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._energy import Hamiltonian, MechParams
from ._geometry import cell_areas
from ._growth import ConstantGrowth
from ._metropolis import relax
from ._state import DEFAULT_HEADROOM, Capacity, pack, unpack_into
from ._tissue import Tissue
from ._topology import divide_cell, remap_wall_state, yield_walls


@dataclasses.dataclass(frozen=True)
class MechanicsOptions:
    """Which energy terms exist and how relaxation runs (static: changing these recompiles)."""

    terms: tuple = ("area", "wall_springs")
    criterion: str = "virtualleaf"  # "virtualleaf" | "per_node" | "fixed"
    proposal: str = "square"  # "square" (VirtualLeaf) | "disk" (the paper)
    max_sweeps: int = 1000
    min_sweeps: int = 1
    check_simple: bool = True


@dataclasses.dataclass(frozen=True)
class TopologyOptions:
    """Host-side topology updates."""

    division: bool = True
    yielding: bool = True
    yielding_threshold: float = 4.0
    collapse_node_threshold: float = 0.05


class SimulationError(RuntimeError):
    """A run cannot continue (failed chemistry solve, invalid tissue); the message says where."""


@eqx.filter_jit
def _energy(ham, state, params):
    return ham.energy(state, params)


@functools.partial(jax.jit, static_argnames=("ham", "criterion", "proposal", "check_simple"))
def _relax_step(state, ham, params, key, step, max_sweeps, criterion, proposal, min_sweeps,
                check_simple):
    """One program per growth step: derive the step key, relax, and measure the relaxed energy
    (an eager ``fold_in`` and a separate energy call each cost a dispatch per step)."""
    state, st = relax(state, ham, params, jax.random.fold_in(key, step), max_sweeps, criterion,
                      proposal, min_sweeps, check_simple)
    return state, st, ham.energy(state, params)


@eqx.filter_jit
def _housekeep(rule, state, base_area):
    areas = cell_areas(state)
    return rule(state, areas, base_area)


class Simulation:
    """A running growth simulation (host object owning the tissue and its packed state).

    Args:
        tissue: the host tissue (modified in place as the run proceeds).
        params: mechanical parameters (:class:`MechParams`).
        mechanics: :class:`MechanicsOptions`, or ``None`` to skip relaxation entirely.
        topology: :class:`TopologyOptions`, or ``None`` for a fixed topology.
        housekeeping: a rule ``(state, areas, base_area) -> Housekeeping``, or ``None`` (no growth
            and no division decisions); default ``"constant"``, :class:`ConstantGrowth` ``()``.
        chemistry: an object with ``solve(state, step) -> (state, info)`` and optionally
            ``on_divide(tissue, divisions)``; ``None`` for mechanics only (no ODE is ever built).
        seed: run seed. dtype: float dtype of the device state.
        capacity: starting capacity (grown as needed, never shrunk). Without one, a tissue whose
            topology cannot change (``topology`` None or neither division nor yielding) is packed
            without headroom: its padded arrays are only rounded up to powers of two.
    """

    def __init__(self, tissue: Tissue, params: MechParams | None = None,
                 mechanics: MechanicsOptions | None = MechanicsOptions(),
                 topology: TopologyOptions | None = TopologyOptions(),
                 housekeeping: Any = "constant", chemistry: Any = None, seed: int = 0,
                 dtype=jnp.float64, capacity: Capacity | None = None):
        self.tissue = tissue
        self.params = params if params is not None else MechParams()
        self.mechanics = mechanics
        self.topology = topology
        # (the default is built here, not in the signature: building it at import would start
        # JAX's backends before a caller could set XLA flags, see _screen.use_host_devices)
        constant = isinstance(housekeeping, str) and housekeeping == "constant"
        self.housekeeping = ConstantGrowth() if constant else housekeeping
        self.chemistry = chemistry
        self.seed = int(seed)
        self.dtype = dtype
        self.ham = Hamiltonian.from_names(mechanics.terms) if mechanics else None
        self._key = jax.random.PRNGKey(self.seed)
        static = topology is None or not (topology.division or topology.yielding)
        self.state = pack(tissue, capacity, dtype, headroom=1.0 if static else DEFAULT_HEADROOM)
        self.n_packs = 1

    @property
    def capacity(self) -> Capacity:
        return self.state.capacity

    def _repack(self):
        self.state = pack(self.tissue, self.state.capacity, self.dtype)
        self.n_packs += 1

    def step(self) -> dict:
        """Run one growth step; returns a record for ``summary.csv``."""
        t0 = _time.perf_counter()
        t = self.tissue
        step = t.step
        state = self.state
        energy = None
        rec = {"step": step + 1}
        if self.mechanics is not None:
            m = self.mechanics
            state, st, energy = _relax_step(state, self.ham, self.params, self._key, step,
                                            m.max_sweeps, m.criterion, m.proposal, m.min_sweeps,
                                            m.check_simple)
            sweeps, props, acc = int(st.sweeps), int(st.proposals), int(st.accepted)
            rec.update(sweeps=sweeps, proposals=props,
                       accept_rate=acc / props if props else 0.0, hit_cap=bool(st.hit_cap))
        else:
            rec.update(sweeps=0, proposals=0, accept_rate=0.0, hit_cap=False)
        if self.chemistry is not None:
            state, info = self.chemistry.solve(state, step)
            rec.update(info or {})
        divide = None
        if self.housekeeping is not None:
            hk = _housekeep(self.housekeeping, state, jnp.asarray(t.base_area, state.pos.dtype))
            state = eqx.tree_at(lambda s: (s.target_area, s.cell_type), state,
                                (hk.target_area.astype(state.target_area.dtype),
                                 hk.cell_type.astype(state.cell_type.dtype)))
            divide = hk.divide  # fetched to the host only when divisions are on
        self.state = state
        unpack_into(state, t)
        if self.housekeeping is not None:
            t.cell["cell_type"] = np.array(hk.cell_type, np.int32)[: t.n_cells]
        changed, divisions = self.update_topology(divide)
        t.step = step + 1
        if self.chemistry is None:
            t.time = float(t.step)  # mechanics only: time counts growth steps
        if changed:
            self._repack()
        else:
            self.state = eqx.tree_at(lambda s: (s.step, s.time), self.state,
                                     (jnp.asarray(t.step, jnp.int32),
                                      jnp.asarray(t.time, self.state.time.dtype)))
        rec.update(time=t.time, cells=t.n_cells, nodes=t.n_nodes, divisions=len(divisions))
        # Energy of the relaxed tissue (before this step's growth and divisions).
        rec["energy"] = float(energy) if energy is not None else 0.0
        rec["wall_s"] = _time.perf_counter() - t0
        return rec

    def update_topology(self, divide) -> tuple[bool, list]:
        """The host half of a growth step, after ``unpack_into``: divide the cells flagged in
        ``divide`` (``(C,)`` bool, host or device array, or ``None``) over their short axes,
        yield long walls, and remap the wall-side amounts (shared by length) and wall types onto
        the new walls; the chemistry's ``on_divide`` hook sees the divisions. Shared by
        :class:`BatchSimulation`.

        Returns ``(changed, divisions)``: whether the topology changed (the caller repacks) and
        the ``DivisionResult`` list.
        """
        t = self.tissue
        topo_opts = self.topology
        changed, divisions = False, []
        if divide is not None and topo_opts is not None and topo_opts.division:
            cells = np.nonzero(np.asarray(divide)[: t.n_cells])[0]
            if cells.size:
                old_topo, old_pos = t.topology, t.pos.copy()
                old_state, old_type = dict(t.wall_state), dict(t.wall_type)
                parent_of = list(range(t.n_cells))
                for c in cells.tolist():
                    r = divide_cell(t, c, float(self.params.edge_rest_length),
                                    topo_opts.collapse_node_threshold)
                    if r is not None:
                        divisions.append(r)
                        parent_of.append(c)
                if divisions:
                    changed = True
                    remap_wall_state(t, old_topo, old_pos, old_state, old_type,
                                     np.asarray(parent_of))
                    if self.chemistry is not None and hasattr(self.chemistry, "on_divide"):
                        self.chemistry.on_divide(t, divisions)
        if topo_opts is not None and topo_opts.yielding:
            thr = topo_opts.yielding_threshold * float(self.params.edge_rest_length)
            old_topo, old_pos = t.topology, t.pos.copy()
            old_state, old_type = dict(t.wall_state), dict(t.wall_type)
            if yield_walls(t, thr):
                changed = True
                remap_wall_state(t, old_topo, old_pos, old_state, old_type, np.arange(t.n_cells))
        return changed, divisions

    def run(self, steps: int, max_cells: int | None = None, callback=None) -> list:
        """Run up to ``steps`` growth steps, stopping once the tissue has ``max_cells`` cells.

        ``callback(sim, record)`` is called after every step (saving frames, progress bars);
        returning ``False`` from it stops the run. Returns the list of step records.
        """
        records = []
        for _ in range(int(steps)):
            rec = self.step()
            records.append(rec)
            if callback is not None and callback(self, rec) is False:
                break
            if max_cells is not None and self.tissue.n_cells >= max_cells:
                break
        return records
