"""Batched simulation: many members of one scene family run together as one vmapped program.

A batch is a list of :class:`jaxleaf.mechanics.simulate.Simulation` objects that share their static
configuration (energy terms, relaxation options, topology switches, chemistry model class and
solver, dtype) but not their traced parameters (:class:`MechParams`, growth rates, model rates)
nor their seeds. One :meth:`BatchSimulation.step` runs, for all running members at once:

1. relaxation: :func:`jaxleaf.mechanics.metropolis.relax` vmapped over the stacked states, the
   stacked ``MechParams`` and the per-member keys ``fold_in(PRNGKey(seed_m), step_m)`` (exactly the
   key :class:`Simulation` uses), so the while loop runs until the slowest member has converged;
2. chemistry: the growth-loop solve of :mod:`jaxleaf.chemistry.solver` vmapped over the stacked
   models (per-member dilution references and per-cell fields, as :meth:`Chemistry.solve` computes
   them);
3. housekeeping (the growth rule) vmapped over the stacked rules;
4. on the host, per member, only numpy work: the relaxed arrays are copied into the member's
   tissue (``unpack_into``) and divisions, yielding and wall remapping are applied with the
   :mod:`jaxleaf.mechanics.topology` functions exactly as ``Simulation.step`` applies them
   (both call :meth:`Simulation.update_topology`); only members whose
   topology changed are repacked, and their rows are scattered into the device batch.
   Driving each member's own ``Simulation.step`` instead was measured to cost ~3-8 ms per member
   and step in jit dispatches and transfers, more than the batched relaxation saves.

All members share one padded :class:`Capacity`: when any member outgrows it, every member is
repacked into the grown capacity. The Metropolis kernel's random draws are per node id, not per
padded slot (:mod:`jaxleaf.mechanics.metropolis`, "Randomness"), so a member reproduces its
single run (``Simulation`` at its own capacity) bit for bit at any batch capacity
(tests/mechanics/test_padding_independence.py).

Members that finish (``steps`` done, ``max_cells`` reached), fail (an exception in their host step,
a failed chemistry solve) or diverge (non-finite positions) are frozen: their slots at once repeat a
running member (results dropped), so a diverged member cannot hold up the while loops, and the
program shrinks to the next power of two of running members when that is narrower (few shapes,
few compiles); a ``"map"`` batch of growth without chemistry keeps its width instead (its spare
slots run no step: one program per capacity level).

Several local devices: the batch axis is sharded over a 1-D mesh of ``jax.devices()``
(``jax.sharding.NamedSharding``); the batch width is then a multiple of the device count. In
``"map"`` mode each device maps over its own members (``jax.shard_map``; the compiler's automatic
partitioning of a ``lax.map`` over a sharded axis ran no faster than one device). On a CPU,
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` makes N host devices, so one process uses
N cores this way (``jaxleaf screen`` sets it; benchmarks/README.md).

Chemistry-only screens on a fixed tissue skip all of this: :func:`integrate_batch` is one
:func:`jaxleaf.chemistry.solver.integrate`-style solve vmapped (or mapped in chunks) over
parameter sets.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..tissue.packing import Capacity, TissueState, pack
from .batch_chemistry import chemistry_step, integrate_batch
from .batch_device import (
    MODES,
    _copy_rows,
    _dynamic_host,
    _energy_batch,
    _housekeep_batch,
    _loop_batch,
    _Mesh,
    _set_rows,
    _stack_states,
    fetch,
    stack_trees,
)
from .batch_members import (
    DIVERGED,
    FAILED,
    OK,
    RUNNING,
    MemberStatus,
    _signature,
    host_step,
    sync_member,
    yield_member,
)
from .energy import Hamiltonian
from .export_cache import batch_call
from .loop import CHUNK, DIVIDE, NONFINITE, YIELD, Partial
from .records import BatchStepRecord
from .simulate import loop_args

#: wall seconds of this process's batched grow-loop calls, from the call to its outputs being
#: ready (``loop_s``: device work, plus the call's dispatch and, on a level's first call, loading
#: or compiling its program), and their count (benchmarks/screen_warm.py reads them)
timers = {"loop_s": 0.0, "loop_calls": 0}


class BatchSimulation:
    """Run several simulations of one scene family as one vmapped program (module docstring).

    Args:
        sims: the members, as :class:`Simulation` objects (e.g. ``load_scene(...).simulation()``)
            sharing their static configuration. Their tissue, parameters, housekeeping rule,
            chemistry, topology options and seed are used; their tissues are advanced in place;
            their ``state`` is not (use :meth:`state`). Do not step them yourself meanwhile.
        capacity: the shared starting capacity (grown to the members' needs, never shrunk).
        devices: devices to shard the batch axis over (default ``jax.devices()``, at most one
            per member).
        mode: ``"vmap"`` (members in lock-step) or ``"map"`` (one after another in one program).

    Attributes:
        sims: the members (``sims[m].tissue`` is member ``m``'s tissue).
        status: a :class:`MemberStatus` per member. records: per-member step records
            (:class:`~jaxleaf.mechanics.records.BatchStepRecord`).
        capacity: the shared capacity.
    """

    def __init__(self, sims: list, capacity: Capacity | None = None, devices=None,
                 mode: str = "vmap"):
        if mode not in MODES:
            raise ValueError(f"unknown batch mode {mode!r}; choose one of {', '.join(MODES)}")
        self.mode = mode
        if not sims:
            raise ValueError("a batch needs at least one member")
        sig = _signature(sims[0])
        for m, s in enumerate(sims[1:], 1):
            if _signature(s) != sig:
                raise ValueError(f"batch member {m} differs from member 0 in its static "
                                 "configuration (effects, relaxation options, growth rule, "
                                 "chemistry model or solver, dtype): run it in another batch")
        self.sims = list(sims)
        s0 = sims[0]
        self.mechanics, self.topology, self.dtype = s0.mechanics, s0.topology, s0.dtype
        self.ham = (Hamiltonian.from_names(self.mechanics.terms, self.mechanics.element_rule)
                    if self.mechanics is not None else None)
        self.has_chemistry = s0.chemistry is not None
        self.has_housekeeping = s0.housekeeping is not None
        #: a host hook after housekeeping (a model's after_housekeeping): one step per call
        self.has_host_hook = s0.after_housekeeping is not None
        # A "map" batch of growth without chemistry keeps its width as members stop: their
        # slots then run no step (max_steps 0) and cost next to nothing, while each narrower
        # width is one more program per capacity level to compile or load (benchmarks/README.md,
        # "Warm screens"). Lock-step vmap and the chemistry solve do spend work on spare slots.
        self._keep_width = (mode == "map" and not self.has_chemistry
                            and not self.has_host_hook and self.mechanics is not None)
        self._base_keys = [jax.random.PRNGKey(s.seed) for s in sims]
        self.status = [MemberStatus(steps=int(s.tissue.step)) for s in sims]
        self.records: list[list] = [[] for _ in sims]
        self._mesh = _Mesh(devices, len(sims))
        #: a host-resident batch (one CPU device): its rows stay numpy arrays on the host, the
        #: programs take them as they are and their outputs come back as numpy views, so no
        #: row update, fetch or put goes through jax's per-leaf Python transfers
        #: (batch_device._set_rows; benchmarks/README.md, "A warm worker's host work")
        self._host = self._mesh.n == 1 and self._mesh.devices[0].platform == "cpu"
        #: where the batch's rows live: the host (None), sharded over the mesh, or committed to
        #: its one device (every leaf alike: mixed committed and uncommitted inputs would
        #: compile twice)
        self._placement = (None if self._host else self._mesh.sharding
                           or jax.sharding.SingleDeviceSharding(self._mesh.devices[0]))
        cap = capacity
        for s in sims:
            cap = s.capacity if cap is None else cap.grow(s.capacity)
        self.capacity = cap
        self._slots: tuple = ()
        self._batch = None
        self._cache: dict = {}
        self.n_rebuilds = 0
        #: growth steps a member may run in one :meth:`step` (set by :meth:`run`; default one)
        self._budget: dict = {}

    # ------------------------------------------------------------------ bookkeeping
    def __len__(self) -> int:
        return len(self.sims)

    @property
    def member_mesh(self):
        """The members' layout over the devices (``put`` places a stacked tree, ``mesh`` is the
        jax mesh or ``None``)."""
        return self._mesh

    @property
    def running(self) -> list:
        return [m for m, st in enumerate(self.status) if st.status == RUNNING]

    def state(self, m: int) -> TissueState:
        """Member ``m``'s current tissue packed at the batch capacity."""
        s = self.sims[m]
        return pack(s.tissue, self.capacity, s.dtype)

    def freeze(self, m: int, status: str, message: str = "") -> None:
        """Stop member ``m`` (``ok``/``failed``/``diverged``); its slot is reused."""
        st = self.status[m]
        if st.status == RUNNING:
            st.status, st.message = status, message

    def stacked(self, what: str, build: Callable):
        """``build()`` (a stacked pytree of the current slots' members), placed on the devices
        and cached per ``(what, slots)``."""
        key = (what, self._slots)
        if key not in self._cache:
            if len(self._cache) > 32:
                self._cache.clear()
            self._cache[key] = self._mesh.put(build())
        return self._cache[key]

    def _rebuild(self) -> None:
        """Pack every running member at the (grown) capacity into a fresh batch of the width
        their number needs."""
        run = self.running
        states = {}
        for m in run:  # as numpy: stacked on the host, then one transfer (_stack_states)
            s = self.sims[m]
            st = pack(s.tissue, self.capacity, s.dtype, device=False)
            self.capacity = self.capacity.grow(st.capacity)
            states[m] = st
        for m in run:  # someone grew: repack the others into the grown capacity
            if states[m].capacity != self.capacity:
                states[m] = pack(self.sims[m].tissue, self.capacity, self.dtype, device=False)
        w = self._mesh.width(len(run))
        if self._keep_width and self._slots:
            w = max(w, len(self._slots))
        self._slots = tuple(self._mesh.layout(run, w))
        self._batch = _stack_states([states[m] for m in self._slots], self._placement,
                                    host=self._host)
        self.n_rebuilds += 1

    def _refill(self) -> None:
        """After members stopped: shrink the batch (to the next power of two of the running
        members) or let the stopped members' slots repeat a running member, so that a frozen,
        perhaps diverged, member never holds the vmapped loops up."""
        run = self.running
        if not run:
            return
        if not self._keep_width and self._mesh.width(len(run), len(self._slots)) < len(
                self._slots):
            self._rebuild()
            return
        stale = [j for j, m in enumerate(self._slots) if self.status[m].status != RUNNING]
        if not stale:
            return
        src = self._slots.index(run[0])
        slots = list(self._slots)
        for j in stale:
            slots[j] = run[0]
        self._batch = _copy_rows(self._batch, np.array(stale), np.array([src] * len(stale)),
                                 self._placement)
        self._slots = tuple(slots)

    # ------------------------------------------------------------------ one step
    def step(self, on_finish: Callable | None = None) -> dict:
        """One growth step of every running member. Returns ``{member: record}`` (the record
        :meth:`Simulation.step` gives, without ``energy``); ``on_finish(batch, m)`` is called
        for a member that fails or diverges in this step."""
        t0 = _time.perf_counter()
        if not self.running:
            return {}
        if self._batch is None:
            self._rebuild()
        else:
            self._refill()
        slots = self._slots
        first: dict = {}
        for j, m in enumerate(slots):
            first.setdefault(m, j)
        run = [m for m in first if self.status[m].status == RUNNING]
        sims = [self.sims[m] for m in slots]
        batch = self._batch
        steps = np.array([s.tissue.step for s in sims], np.int32)
        stats, bad = None, set()
        put = self._mesh.put  # inputs sharded as the kernels were compiled for
        divide = None
        in_loop = self.has_housekeeping and not self.has_chemistry and not self.has_host_hook
        if self.mechanics is not None:
            batch, stats, divide, steps = self._relax(batch, slots, first, run, bad, steps,
                                                      in_loop)
        infos: dict = {}
        if self.has_chemistry:
            batch = chemistry_step(self, batch, slots, first, run, bad, infos)
        if self.has_housekeeping and not (in_loop and self.mechanics is not None):
            rules = self.stacked("rules", lambda: stack_trees([s.housekeeping for s in sims]))
            bases = jnp.asarray(np.array([s.tissue.base_area for s in sims], self.dtype))
            batch, divide = _housekeep_batch(put(rules), put(batch), put(bases))
            divide = np.asarray(divide)
        if self._host:  # the device's outputs back as numpy (views)
            batch = fetch(batch)
        self._batch = batch
        host = fetch(batch.data)  # every member's data, as numpy
        out, changed_rows = {}, {}
        regrow = False
        for m in run:
            if m in bad:
                continue
            j = first[m]
            view = jax.tree.map(lambda x: x[j], host)  # member m's Data (numpy)
            try:
                n_done = len(stats[m]) if stats is not None else 1
                recs, new_state = host_step(self, m, view,
                                                  None if divide is None else divide[j], n_done)
            except Exception as e:  # noqa: BLE001  (one member's failure freezes it only)
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                self.freeze(m, FAILED, f"{type(e).__name__}: {msg}")
                bad.add(m)
                continue
            if stats is not None:
                for rec, st in zip(recs, stats[m]):
                    rec.update(st)
            rec = recs[-1]
            rec.update(infos.get(m, {}))
            if new_state is not None:
                if new_state.capacity != self.capacity:
                    self.capacity = self.capacity.grow(new_state.capacity)
                    regrow = True
                changed_rows[j] = new_state
            recs = [BatchStepRecord.from_dict(r) for r in recs]
            self.records[m].extend(recs)
            self.status[m].steps = int(self.sims[m].tissue.step)
            out[m] = recs[-1]
        # step and time of every row (a repacked row carries them already)
        tt = np.array([self.sims[m].tissue.time for m in slots], np.dtype(self.dtype))
        st_ = np.array([self.sims[m].tissue.step for m in slots], np.int32)
        self._batch = eqx.tree_at(lambda s: (s.data.step, s.data.time), self._batch,
                                  (st_, tt) if self._host
                                  else tuple(jax.device_put((st_, tt), self._placement)))
        if regrow:
            self._rebuild()
        elif changed_rows:
            self._batch = _set_rows(self._batch, changed_rows, self._placement)
        for m in bad:
            if on_finish is not None:
                on_finish(self, m)
        dt = _time.perf_counter() - t0
        for m in run:
            self.status[m].wall_s += dt / len(run)
        return out

    def _relax(self, batch, slots, first, run, bad, steps, in_loop):
        """One growth step's relaxation of every running member: :func:`_loop_batch` with one
        step per member, called again for the members that stopped to yield (their host
        yielding, as :class:`Simulation`'s, then a repack of their row) until every member's
        step has ended; with ``in_loop`` the housekeeping rule runs on the device at the end of
        the step, as in :class:`Simulation`. Returns the batch, the per-member step statistics
        and the division flags (``in_loop``) by slot."""
        mo = self.mechanics
        sims = [self.sims[m] for m in slots]
        put = self._mesh.put
        dt = np.dtype(self.dtype)
        params = self.stacked("params", lambda: stack_trees([s.params for s in sims]))
        keys = self.stacked("keys", lambda: jnp.stack([self._base_keys[m] for m in slots]))
        rules = (self.stacked("rules", lambda: stack_trees([s.housekeeping for s in sims]))
                 if in_loop else None)
        opts, thr = loop_args(sims[0])
        yt = np.array([thr * float(s.params.edge_rest_length) for s in sims], dt)
        bases = np.array([s.tissue.base_area for s in sims], dt)
        B = len(slots)
        parts = Partial(*[np.zeros(B, x.dtype) for x in Partial.zero()])
        # host-resident: numpy inputs as they are (the call places them); else on the devices
        arr = (lambda x: x) if self._host else (lambda x: put(jnp.asarray(x)))
        todo = {m for m in run if m not in bad}
        stats, divide = {m: [] for m in todo}, np.zeros((B, self.capacity.C), bool)
        # growth steps each member may run in this call: one, or with the housekeeping on the
        # device up to its budget (BatchSimulation.run), returning at its first division
        want = {m: (min(CHUNK, max(int(self._budget.get(m, 1)), 1)) if in_loop else 1)
                for m in todo}
        steps = np.array(steps, np.int32)
        while todo:
            n = np.array([want[m] - len(stats[m]) if (m in todo and first[m] == j) else 0
                          for j, m in enumerate(slots)], np.int32)
            t_call = _time.perf_counter()
            with jax.named_scope("relax"):
                # through the exported program of this level, width and mode when the
                # persistent cache is on (one device; export_cache), else the jitted batch
                out = batch_call(_loop_batch, put(batch), self.ham, put(rules), put(params),
                                 put(keys), arr(steps), arr(bases), arr(n),
                                 np.int32(mo.max_sweeps), np.int32(mo.min_sweeps), arr(yt),
                                 put(parts),
                                 opts=tuple(sorted(opts.items())), mode=self.mode,
                                 mesh=self._mesh.mesh)
            out = jax.block_until_ready(out)  # (the fetch below would wait for it anyway)
            timers["loop_s"] += _time.perf_counter() - t_call
            timers["loop_calls"] += 1
            if self._host:
                out = fetch(out)
            batch = eqx.tree_at(lambda s: (s.data.pos, s.data.target_area, s.data.cell_type), batch,
                                (out.pos, out.target_area, out.cell_type))
            if out.base_length is not None:  # wall elements grew plastically
                batch = eqx.tree_at(lambda s: s.data.he_base_length, batch, out.base_length)
            h = fetch((out.reason, out.n_steps, out.sweeps, out.proposals,
                       out.accepted, out.hit_cap, out.partial))
            reason, nst, sw, pr, ac, cap, part_h = h
            parts = Partial(*[np.asarray(x) for x in part_h])
            if in_loop and np.any(reason == DIVIDE):
                dv = np.asarray(out.divide)
                for m in todo:
                    if reason[first[m]] == DIVIDE:
                        divide[first[m]] = dv[first[m]]
            changed, regrow, host = {}, False, None
            for m in sorted(todo):
                j = first[m]
                for i in range(int(nst[j])):  # the member's completed steps
                    p_ = int(pr[j, i])
                    stats[m].append(dict(sweeps=int(sw[j, i]), proposals=p_,
                                         accept_rate=int(ac[j, i]) / p_ if p_ else 0.0,
                                         hit_cap=bool(cap[j, i])))
                steps[j] += int(nst[j])
                if reason[j] == NONFINITE:
                    self.freeze(m, DIVERGED, f"non-finite node positions at step "
                                f"{self.sims[m].tissue.step + 1}")
                    bad.add(m)
                    todo.discard(m)
                elif reason[j] == YIELD:
                    try:
                        if host is None:  # one fetch for every member that yields
                            host = _dynamic_host(batch)
                        changed[j] = yield_member(self, m, host, j)
                        regrow = regrow or (changed[j] is not None
                                            and changed[j].capacity != self.capacity)
                    except Exception as e:  # noqa: BLE001  (one member's failure freezes it)
                        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                        self.freeze(m, FAILED, f"{type(e).__name__}: {msg}")
                        bad.add(m)
                        todo.discard(m)
                elif reason[j] == DIVIDE or len(stats[m]) >= want[m]:
                    todo.discard(m)
            changed = {j: st for j, st in changed.items() if st is not None}
            if regrow:
                # a member outgrew the batch: every running member's mid-step arrays into its
                # tissue (the yielded ones are there already), then all repacked at the grown
                # capacity (same members, same slots)
                for st in changed.values():
                    self.capacity = self.capacity.grow(st.capacity)
                host = _dynamic_host(batch) if host is None else host
                for m in self.running:
                    if first[m] not in changed:
                        sync_member(self, m, host, first[m])
                self._rebuild()
                batch = self._batch
                if in_loop:  # the flags of members that divided in this call carry over
                    grown = np.zeros((B, self.capacity.C), bool)
                    grown[:, :divide.shape[1]] = divide
                    divide = grown
            elif changed:
                batch = _set_rows(batch, changed, self._placement)
        return batch, stats, divide, steps

    # ------------------------------------------------------------------ running
    def run(self, steps, max_cells=None, on_finish: Callable | None = None,
            callback: Callable | None = None) -> list:
        """Run every member for up to ``steps`` growth steps (an int or one per member), stopping
        a member once it has ``max_cells`` cells (``None``/0: no limit; an int or one per member).

        ``on_finish(batch, m)`` is called once for each member when it stops (ok, failed or
        diverged); ``callback(batch, records)`` after every step (returning ``False`` stops).
        Returns :attr:`status`.
        """
        B = len(self.sims)
        steps = [int(steps)] * B if np.ndim(steps) == 0 else [int(x) for x in steps]
        if max_cells is None or np.ndim(max_cells) == 0:
            max_cells = [max_cells] * B
        start = [int(s.tissue.step) for s in self.sims]
        for st in self.status:  # a member that stopped cleanly may run on; failures stay frozen
            if st.status == OK:
                st.status, st.message = RUNNING, ""
        done = set()

        def finish(b, m):
            if m not in done:
                done.add(m)
                if on_finish is not None:
                    on_finish(b, m)

        def check():
            for m in self.running:
                s = self.sims[m]
                if s.tissue.step - start[m] >= steps[m]:
                    self.freeze(m, OK, "steps done")
                elif max_cells[m] and s.tissue.n_cells >= max_cells[m]:
                    self.freeze(m, OK, "max_cells reached")
                if self.status[m].status != RUNNING:
                    finish(self, m)

        check()
        while self.running:
            # members without chemistry run up to their remaining steps per call (the device
            # loop returns at each member's divisions, so max_cells is checked after them)
            self._budget = {m: steps[m] - (self.sims[m].tissue.step - start[m])
                            for m in self.running}
            try:
                recs = self.step(on_finish=finish)
            finally:
                self._budget = {}
            check()
            if callback is not None and callback(self, recs) is False:
                break
        return self.status

    def energies(self) -> np.ndarray:
        """``(members,)`` total energy of every member's current tissue (NaN without mechanics)."""
        if self.ham is None:
            return np.full(len(self.sims), np.nan)
        states = [self.state(m) for m in range(len(self.sims))]
        cap = states[0].capacity
        for st in states:
            cap = cap.grow(st.capacity)
        states = [st if st.capacity == cap else pack(s.tissue, cap, s.dtype)
                  for st, s in zip(states, self.sims)]
        params = stack_trees([s.params for s in self.sims])
        return np.asarray(_energy_batch(self.ham, _stack_states(states), params))


__all__ = ["MODES", "BatchSimulation", "MemberStatus", "integrate_batch", "stack_trees"]
