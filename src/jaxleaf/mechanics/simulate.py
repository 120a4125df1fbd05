"""The growth loop: relax (device) -> chemistry (device) -> housekeeping -> topology (host).

One growth step, as in VirtualLeaf's main loop:
1. relax node positions by checkerboard Metropolis sweeps (if any energy term is enabled);
2. solve the reaction-transport system over ``rd_dt`` (if the scene has chemistry);
3. housekeeping: target-area growth and the division decision (a model or ConstantGrowth),
   then, for a model with one, its host hook ``after_housekeeping(tissue)`` (per-element stiffness
   and base lengths, per-cell values, as VirtualLeaf's ``CellHouseKeeping``);
4. on the host: divisions over the short axis, yielding of long elements, wall remapping,
   colours for new nodes; the state is repacked only when the topology changed, into capacities
   that never shrink (so within capacity nothing recompiles).

Randomness: the key of step ``s`` is ``fold_in(PRNGKey(seed), s)``; a run restarted from a
checkpoint of step ``s`` (tissue, colours, capacity) continues bit-identically.
"""

from __future__ import annotations

import dataclasses
import time as _time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import SimulationError as SimulationError
from ..tissue.packing import DEFAULT_HEADROOM, Capacity, pack, unpack_into
from ..tissue.tissue import Tissue
from .energy import Hamiltonian, MechParams
from .export_cache import grow_loop  # the engine's, or its exported program (cache on)
from .geometry import cell_areas
from .growth import ConstantGrowth
from .loop import CHUNK, DIVIDE, NONFINITE, YIELD, Partial
from .records import StepRecord
from .topology import divide_cell, remap_wall_state, split_reference_areas, yield_walls


@dataclasses.dataclass(frozen=True)
class MechanicsOptions:
    """Which energy terms exist and how relaxation runs (static: changing these recompiles)."""

    terms: tuple = ("area", "wall_springs")
    criterion: str = "virtualleaf"  # "virtualleaf" | "per_node" | "fixed"
    proposal: str = "square"  # "square" (VirtualLeaf) | "disk" (the paper)
    max_sweeps: int = 1000
    min_sweeps: int = 1
    check_simple: bool = True
    #: where the ``wall_elements`` term applies its element formula: "per_element" (an energy)
    #: | "virtualleaf_corner" (VirtualLeaf2021's per-corner rule; see energy.WallElements)
    element_rule: str = "per_element"


@dataclasses.dataclass(frozen=True)
class TopologyOptions:
    """Host-side topology updates."""

    division: bool = True
    yielding: bool = True
    yielding_threshold: float = 4.0
    collapse_node_threshold: float = 0.05


@eqx.filter_jit
def _energy(ham, state, params):
    return ham.energy(state, params)


@eqx.filter_jit
def _housekeep(rule, state, base_area):
    areas = cell_areas(state)
    return rule(state, areas, base_area)


def loop_args(sim) -> dict:
    """The static and traced options of :func:`jaxleaf.mechanics.loop.grow_loop` for a simulation's
    mechanics and topology (shared by :class:`Simulation` and batches)."""
    m, topo = sim.mechanics, sim.topology
    yielding = topo is not None and topo.yielding
    thr = topo.yielding_threshold if yielding else 0.0
    return dict(criterion=m.criterion, proposal=m.proposal, check_simple=m.check_simple,
                yielding=yielding), thr


class Simulation:
    """A running growth simulation (host object owning the tissue and its packed state).

    One growth step follows VirtualLeaf's ``TimeStep`` order (``VirtualLeaf.cpp``): Metropolis
    sweeps, each followed by yielding (node insertion into long elements), until the relaxation
    criterion holds; then, for a scene with chemistry, the reaction-transport solve over ``rd_dt``
    on the relaxed tissue (VirtualLeaf solves after housekeeping, on the divided tissue: see
    "Where jaxleaf differs" in the README); then housekeeping (growth and the division decision)
    and the divisions. The sweeps, yield tests and (without chemistry) the housekeeping of many
    steps run in one device program (:func:`jaxleaf.mechanics.loop.grow_loop`) that returns to the
    host only to yield, to divide, or when the requested steps are done.

    Args:
        tissue: the host tissue (modified in place as the run proceeds).
        params: mechanical parameters (:class:`MechParams`).
        mechanics: :class:`MechanicsOptions`, or ``None`` to skip relaxation entirely.
        topology: :class:`TopologyOptions`, or ``None`` for a fixed topology.
        housekeeping: a rule ``(state, areas, base_area) -> Housekeeping``, or ``None`` (no growth
            and no division decisions); default ``"constant"``, :class:`ConstantGrowth` ``()``.
        chemistry: an object with ``solve(state, step, tissue) -> (state, info)`` and
            ``on_divide(tissue, divisions)`` (:class:`jaxleaf.chemistry.solver.Chemistry`);
            ``None`` for mechanics only (no ODE is ever built).
        after_housekeeping: a host hook ``(tissue) -> bool`` run after every step's housekeeping
            and before its divisions (:meth:`jaxleaf.models.AbstractModel.after_housekeeping`;
            True: it changed the element values or cell values, and the state is repacked).
            Default: the chemistry's (its model's hook, None for a model without one). With a
            hook the device loop ends after every step (as it does with chemistry); without one
            nothing changes.
        seed: run seed. dtype: float dtype of the device state.
        capacity: starting capacity (grown as needed, never shrunk). Without one, a tissue whose
            topology cannot change (``topology`` None or neither division nor yielding) is packed
            without headroom: its padded arrays are only rounded up to powers of two.
    """

    def __init__(self, tissue: Tissue, params: MechParams | None = None,
                 mechanics: MechanicsOptions | None = MechanicsOptions(),
                 topology: TopologyOptions | None = TopologyOptions(),
                 housekeeping: Any = "constant", chemistry: Any = None, seed: int = 0,
                 dtype=jnp.float64, capacity: Capacity | None = None,
                 after_housekeeping: Any = None):
        self.tissue = tissue
        self.params = params if params is not None else MechParams()
        self.mechanics = mechanics
        self.topology = topology
        # (the default is built here, not in the signature: building it at import would start
        # JAX's backends before a caller could set XLA flags, see
        # screening.devices.use_host_devices)
        constant = isinstance(housekeeping, str) and housekeeping == "constant"
        self.housekeeping = ConstantGrowth() if constant else housekeeping
        self.chemistry = chemistry
        if after_housekeeping is None and chemistry is not None:
            after_housekeeping = getattr(chemistry, "after_housekeeping", None)
        self.after_housekeeping = after_housekeeping
        self.seed = int(seed)
        self.dtype = dtype
        self.ham = (Hamiltonian.from_names(mechanics.terms, mechanics.element_rule)
                    if mechanics else None)
        self._key = jax.random.PRNGKey(self.seed)
        static = topology is None or not (topology.division or topology.yielding)
        self.state = pack(tissue, capacity, dtype, headroom=1.0 if static else DEFAULT_HEADROOM)
        self.n_packs = 1
        #: host seconds spent in topology updates and repacking (benchmarks)
        self.host_s = 0.0
        #: seconds from dispatching a device loop to its results on the host (benchmarks)
        self.device_s = 0.0
        #: device programs run (grow_loop calls)
        self.n_calls = 0

    @property
    def capacity(self) -> Capacity:
        return self.state.capacity

    def _repack(self):
        t0 = _time.perf_counter()
        self.state = pack(self.tissue, self.state.capacity, self.dtype)
        self.n_packs += 1
        self.host_s += _time.perf_counter() - t0

    def step(self) -> StepRecord:
        """Run one growth step; returns its :class:`~jaxleaf.mechanics.records.StepRecord`."""
        return self.advance(1)[0]

    def advance(self, n: int) -> list[StepRecord]:
        """Run growth steps until ``n`` are done or a division happened (so a caller can stop
        at ``max_cells`` and save frames after topology changes); returns their records (at
        least one if ``n >= 1``), one :class:`~jaxleaf.mechanics.records.StepRecord` per growth
        step (the rows of ``summary.csv``).

        Scenes without chemistry run all their steps in :func:`jaxleaf.mechanics.loop.grow_loop` (up
        to :data:`jaxleaf.mechanics.loop.CHUNK` per device call); with chemistry, one step per call.
        """
        out: list = []
        n = int(n)
        while len(out) < n:
            recs, divided = self._advance_once(n - len(out))
            out.extend(StepRecord.from_dict(r) for r in recs)  # filled as dicts by the stages
            if divided:
                break
        return out

    def _advance_once(self, n: int):
        t0 = _time.perf_counter()
        t = self.tissue
        if self.mechanics is None:
            rec = {"step": t.step + 1, "sweeps": 0, "proposals": 0, "accept_rate": 0.0,
                   "hit_cap": False, "energy": 0.0}
            divisions = self._finish_step(self.state, rec, yield_too=True)
            rec["wall_s"] = _time.perf_counter() - t0
            return [rec], bool(divisions)
        # housekeeping on the device, unless a chemistry solve or a host hook follows every step
        in_loop = self.chemistry is None and self.after_housekeeping is None
        rule = self.housekeeping if in_loop else None
        k_max = min(n, CHUNK) if in_loop else 1
        opts, thr = loop_args(self)
        m = self.mechanics
        part = Partial.zero()
        recs: list = []
        while True:
            state = self.state
            td = _time.perf_counter()
            r = grow_loop(state, self.ham, rule, self.params, self._key,
                          np.int32(t.step), np.asarray(t.base_area, state.data.pos.dtype),
                          np.int32(k_max - len(recs)), np.int32(m.max_sweeps),
                          np.int32(m.min_sweeps),
                          np.asarray(thr * float(self.params.edge_rest_length),
                                     state.data.pos.dtype),
                          part, **opts)
            self.n_calls += 1
            reason = int(r.reason)  # waits for the device
            ns = int(r.n_steps)
            self.device_s += _time.perf_counter() - td
            if ns:
                st = jax.device_get((r.sweeps, r.proposals, r.accepted, r.hit_cap, r.energy))
            state = eqx.tree_at(lambda s: (s.data.pos, s.data.target_area, s.data.cell_type), state,
                                (r.pos, r.target_area, r.cell_type))
            if r.base_length is not None:  # wall elements grew plastically
                state = eqx.tree_at(lambda s: s.data.he_base_length, state, r.base_length)
            self.state = state
            for i in range(ns):
                sw, pr, ac = int(st[0][i]), int(st[1][i]), int(st[2][i])
                recs.append({"step": t.step + 1, "sweeps": sw, "proposals": pr,
                             "accept_rate": ac / pr if pr else 0.0, "hit_cap": bool(st[3][i]),
                             "energy": float(st[4][i])})
                if in_loop:
                    t.step += 1
                    t.time += 1.0  # mechanics only: time counts growth steps from the start
                    if i < ns - 1 or reason != DIVIDE:
                        recs[-1].update(time=t.time, cells=t.n_cells, nodes=t.n_nodes,
                                        divisions=0)
            if in_loop and ns:
                self._sync_step()
            if reason == NONFINITE:  # (the failed step is the last counted, in_loop)
                self._nonfinite(state, t.step if in_loop else t.step + 1)
            if reason == YIELD:
                part = r.partial
                self._yield()
                continue
            break
        if in_loop:
            unpack_into(self.state.data, t)
            t.cell["cell_type"] = np.array(r.cell_type, np.int32)[: t.n_cells]
            divisions = []
            if reason == DIVIDE:
                divisions = self._divide(r.divide)
                recs[-1].update(time=t.time, cells=t.n_cells, nodes=t.n_nodes,
                                divisions=len(divisions))
            self._sync_step()
        else:
            divisions = self._finish_step(state, recs[-1], yield_too=False)
        wall = _time.perf_counter() - t0
        for rec in recs:
            rec["wall_s"] = wall / len(recs)
        return recs, bool(divisions)

    def _finish_step(self, state, rec, yield_too: bool) -> list:
        """The rest of a step after relaxation (one step per call): chemistry, housekeeping,
        the host hook after housekeeping, divisions (and, without mechanics, yielding)."""
        t = self.tissue
        step = t.step
        if self.chemistry is not None:
            state, info = self.chemistry.solve(state, step, t)
            rec.update(info or {})
        divide = None
        if self.housekeeping is not None:
            hk = _housekeep(self.housekeeping, state,
                            jnp.asarray(t.base_area, state.data.pos.dtype))
            state = eqx.tree_at(lambda s: (s.data.target_area, s.data.cell_type), state,
                                (hk.target_area.astype(state.data.target_area.dtype),
                                 hk.cell_type.astype(state.data.cell_type.dtype)))
            divide = hk.divide  # fetched to the host only when divisions are on
        self.state = state
        unpack_into(state.data, t)
        if self.housekeeping is not None:
            t.cell["cell_type"] = np.array(hk.cell_type, np.int32)[: t.n_cells]
        hooked = self.run_after_housekeeping()
        changed, divisions = self.update_topology(divide, yielding=yield_too)
        t.step = step + 1
        if self.chemistry is None:
            t.time += 1.0  # mechanics only: one time unit per growth step, from the file's time
        if changed or hooked:
            self._repack()
        else:
            self._sync_step()
        rec.update(time=t.time, cells=t.n_cells, nodes=t.n_nodes, divisions=len(divisions))
        return divisions

    def run_after_housekeeping(self) -> bool:
        """The host hook after housekeeping on the host tissue (after ``unpack_into``, before
        the divisions); returns whether it changed anything (the caller repacks). Shared by
        :class:`BatchSimulation`."""
        if self.after_housekeeping is None:
            return False
        n_cells, topo = self.tissue.n_cells, self.tissue.topology
        changed = bool(self.after_housekeeping(self.tissue))
        if self.tissue.n_cells != n_cells or self.tissue.topology is not topo:
            raise SimulationError("after_housekeeping changed the topology (cells or walls); it "
                                  "may set element and cell values only (divisions are the "
                                  "housekeeping's divide flags)")
        return changed

    def _sync_step(self):
        t = self.tissue
        self.state = eqx.tree_at(lambda s: (s.data.step, s.data.time), self.state,
                                 (np.asarray(t.step, np.int32),
                                  np.asarray(t.time, self.state.data.time.dtype)))

    def _nonfinite(self, state, step):
        pos = np.asarray(state.data.pos)[: self.tissue.n_nodes]
        bad = np.nonzero(~np.all(np.isfinite(pos), axis=1))[0]
        where = f"node {int(bad[0])}" if bad.size else "the energy"
        raise SimulationError(f"non-finite mechanics at step {step}: {where} "
                              f"({bad.size} non-finite node positions)")

    def _yield(self):
        """Insert midpoints into long elements (after a sweep) and repack."""
        t0 = _time.perf_counter()
        t = self.tissue
        unpack_into(self.state.data, t)
        t.cell["cell_type"] = np.array(self.state.data.cell_type, np.int32)[: t.n_cells]
        changed = self.yield_host()
        self.host_s += _time.perf_counter() - t0
        if changed:
            self._repack()

    def yield_host(self) -> bool:
        """Yield long walls of the host tissue (no repack; shared by batches): insert midpoints
        into elements longer than the threshold and remap the wall state; returns whether the
        topology changed."""
        t = self.tissue
        thr = self.topology.yielding_threshold * float(self.params.edge_rest_length)
        old_topo, old_pos = t.topology, t.pos.copy()
        old_state, old_type = dict(t.wall_state), dict(t.wall_type)
        if yield_walls(t, thr):
            remap_wall_state(t, old_topo, old_pos, old_state, old_type, np.arange(t.n_cells))
            return True
        return False

    def _divide(self, divide) -> list:
        t0 = _time.perf_counter()
        changed, divisions = self.update_topology(divide, yielding=False)
        self.host_s += _time.perf_counter() - t0
        if changed:
            self._repack()
        return divisions

    def update_topology(self, divide, yielding: bool = True) -> tuple[bool, list]:
        """The host half of a growth step, after ``unpack_into``: divide the cells flagged in
        ``divide`` (``(C,)`` bool, host or device array, or ``None``) over their short axes,
        then (``yielding``) yield long walls, and remap the wall-side amounts (shared by length)
        and wall types onto the new walls, split the dilution reference areas
        (:func:`jaxleaf.mechanics.topology.split_reference_areas`); the chemistry's
        ``on_divide`` hook sees the divisions. Shared by :class:`BatchSimulation`.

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
                # Wall-element runs set the cut points' element values as VirtualLeaf2021.
                lim = (float(self.params.elastic_limit)
                       if self.ham is not None and self.ham.needs_elements else None)
                for c in cells.tolist():
                    r = divide_cell(t, c, float(self.params.edge_rest_length),
                                    topo_opts.collapse_node_threshold, elastic_limit=lim)
                    if r is not None:
                        divisions.append(r)
                        parent_of.append(c)
                if divisions:
                    changed = True
                    remap_wall_state(t, old_topo, old_pos, old_state, old_type,
                                     np.asarray(parent_of))
                    # the chemistry's dilution reference areas, shared as the geometry is
                    split_reference_areas(t, divisions)
                    if self.chemistry is not None:
                        self.chemistry.on_divide(t, divisions)
        if yielding and topo_opts is not None and topo_opts.yielding:
            changed = self.yield_host() or changed
        return changed, divisions

    def run(self, steps: int, max_cells: int | None = None, callback=None) -> list[StepRecord]:
        """Run up to ``steps`` growth steps, stopping once the tissue has ``max_cells`` cells.

        ``callback(sim, record)`` is called after every step's record (saving frames, progress
        bars; steps between divisions run on the device in one program, so the tissue a callback
        sees is the latest one, not necessarily that step's); returning ``False`` from it stops
        the run. Returns the list of :class:`~jaxleaf.mechanics.records.StepRecord` s.
        """
        records: list = []
        steps = int(steps)
        while len(records) < steps:
            if max_cells is not None and self.tissue.n_cells >= max_cells:
                break
            k = steps - len(records) if callback is None else 1
            for rec in self.advance(k):
                records.append(rec)
                if callback is not None and callback(self, rec) is False:
                    return records
        return records
