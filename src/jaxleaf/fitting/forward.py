"""Forward models of a chemistry fit: the predicted concentrations at trial parameters,
differentiable through the diffrax solve.

Two settings:

1. a **fixed tissue** (:class:`FixedTissue`, from a :class:`Tissue`: a VirtualLeaf leaf from
   ``read_leafml``, a snapshot, a generated tissue): one solve from the tissue's chemicals at
   ``t0`` saving at the data times;
2. a **growing tissue**: :func:`record_history` runs a :class:`Simulation` once and records each
   growth step's geometry and topology, packed at ONE common capacity so every step has the same
   shapes (:class:`GrowthHistory`). The fit replays the chemistry over that history with the
   mechanics held fixed (geometry under ``stop_gradient``, :class:`Replay`): per step, integrate
   over ``rd_dt`` on that step's geometry, then carry the chemicals to the next step's cells with
   the division map (daughters inherit the parent's concentration: a gather with a precomputed
   parent index; wall amounts: a weighted gather reproducing
   :func:`jaxleaf.mechanics.topology.remap_wall_state`) and the dilution factor of
   :class:`jaxleaf.chemistry.solver.Chemistry`. Gradients flow through the chemistry of the growing
   tissue, not through the mechanics. With a model's own housekeeping (growth decided by the
   chemistry) the recorded history is the one of the parameters it was recorded with;
   :class:`jaxleaf.ConstantGrowth` histories do not depend on the chemistry at all.
"""

from __future__ import annotations

import dataclasses
import sys

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..chemistry.solver import (
    Chemistry,
    SolverConfig,
    canonical_model,
    check_reference,
    make_context,
    solve_raw,
)
from ..mechanics.topology import wall_ancestry
from ..models._base import AbstractModel
from ..tissue.packing import TissueState, pack
from .errors import FitError

ADJOINTS = {
    "recursive": diffrax.RecursiveCheckpointAdjoint,
    "direct": diffrax.DirectAdjoint,
    "forward": diffrax.ForwardMode,  # jacfwd (uncertainty); no reverse mode
}


def make_adjoint(adjoint) -> diffrax.AbstractAdjoint:
    """The diffrax adjoint for ``adjoint``: a name of :data:`ADJOINTS` (what fit files give) or a
    ``diffrax.AbstractAdjoint`` instance (used as it is)."""
    if isinstance(adjoint, diffrax.AbstractAdjoint):
        return adjoint
    return ADJOINTS[adjoint]()


def _solve(model, ctx, y0, t0, ts, cfg: SolverConfig, adjoint):
    """The engine's solve (:func:`jaxleaf.chemistry.solver.solve_raw`) saving at ``ts`` with a
    selectable adjoint. Returns ``((chem (T, C, n), wall (T, W, 2, nw)), ok)``."""
    sol, ok = solve_raw(model, ctx, y0, t0, ts[-1], cfg, saveat=diffrax.SaveAt(ts=ts),
                        adjoint=make_adjoint(adjoint))
    return sol.ys, ok


class FixedTissue(eqx.Module):
    """Setting 1: a fixed tissue; predictions at ``ts`` from ``chem0`` at ``t0``."""

    state: TissueState
    fields: dict
    chem0: jnp.ndarray
    wall0: jnp.ndarray
    t0: jnp.ndarray
    ts: jnp.ndarray

    def predict(self, model, cfg: SolverConfig, adjoint):
        """``(chem (T, C, n), ok)``."""
        state = jax.lax.stop_gradient(self.state)
        with jax.named_scope("fit.fixed_solve"):
            ctx = make_context(model, state, self.fields)
            (c, _), ok = _solve(model, ctx, (self.chem0, self.wall0), self.t0, self.ts, cfg,
                                adjoint)
        return c, ok


class Replay(eqx.Module):
    """Setting 2 (device part of a :class:`GrowthHistory`): K recorded steps stacked on a
    leading axis, all at one capacity. Predictions: ``(K + 1, C, n)``, index 0 the initial
    chemicals, index ``k + 1`` the chemicals after step ``k``'s solve."""

    states: TissueState  # (K, ...)
    fields: dict  # name -> (K, C)
    parent: jnp.ndarray  # (K, C) int: previous step's cell of each cell, sentinel C
    ratio: jnp.ndarray  # (K, C) dilution factor applied before the solve
    wall_idx: jnp.ndarray  # (K, W, 2, M) int into the previous wall sides (flat W*2), sentinel
    wall_w: jnp.ndarray  # (K, W, 2, M)
    t0: jnp.ndarray  # (K,)
    t1: jnp.ndarray  # (K,)
    chem0: jnp.ndarray  # (C, n)
    wall0: jnp.ndarray  # (W, 2, nw)

    def predict(self, model, cfg: SolverConfig, adjoint):
        C, n = self.chem0.shape

        def body(carry, x):
            c, w = carry
            st, f, parent, ratio, widx, ww, t0, t1 = x
            st = jax.lax.stop_gradient(st)
            with jax.named_scope("fit.division_map"):
                ext = jnp.concatenate([c, jnp.zeros((1, n), c.dtype)], axis=0)
                c = ext[parent] * ratio[:, None]
                c = jnp.where(st.graph.cell_mask[:, None], c, 0.0)
                W, _, nw = w.shape
                wext = jnp.concatenate([w.reshape(W * 2, nw), jnp.zeros((1, nw), w.dtype)])
                w = jnp.sum(wext[widx] * ww[..., None], axis=-2)
            with jax.named_scope("fit.step_solve"):
                ctx = make_context(model, st, f)
                (cs, ws), ok = _solve(model, ctx, (c, w), t0, t1[None], cfg, adjoint)
            return (cs[0], ws[0]), (cs[0], ok)

        xs = (self.states, self.fields, self.parent, self.ratio, self.wall_idx, self.wall_w,
              self.t0, self.t1)
        _, (cs, oks) = jax.lax.scan(body, (self.chem0, self.wall0), xs)
        return jnp.concatenate([self.chem0[None], cs], axis=0), jnp.all(oks)


@dataclasses.dataclass
class GrowthHistory:
    """A recorded growth run for replaying its chemistry (see the module docstring).

    Attributes:
        replay: the device :class:`Replay` (stacked states at one capacity).
        tissues: host tissue of each step at its solve (relaxed geometry), for positions and
            counts; ``n_cells[k]`` their cell counts (index 0: the initial tissue, as step 0's).
        times: ``(K + 1,)`` prediction times (initial, then the end of each step's solve).
        chem_end: ``(K, n_k, n_chem)`` the simulation's own chemicals after each solve (host list),
            for checking the replay.
        chem_names: cell chemical names.
    """

    replay: Replay
    tissues: list
    times: np.ndarray
    n_cells: list
    chem_end: list
    chem_names: tuple

    @property
    def n_steps(self) -> int:
        return len(self.tissues)

    @property
    def capacity(self) -> int:
        return int(self.replay.chem0.shape[0])


class _Recorder:
    """Wraps a :class:`Chemistry` inside a Simulation and records each solve's inputs."""

    def __init__(self, inner: Chemistry):
        self.inner = inner
        self.records: list = []

    @property
    def housekeeping(self):
        return self.inner.housekeeping

    def solve(self, state, step, tissue):
        inner = self.inner
        t = tissue
        n, C = t.n_cells, state.graph.cell_mask.shape[0]
        ref = np.zeros(n)
        if inner.dilution:
            ref = np.array(state.data.ref_area, np.float64)[:n]
            check_reference(ref, n, step)  # raises as the solve would
        copy = t.copy()
        copy.pos = np.array(state.data.pos, np.float64)[: t.n_nodes]
        copy.cell["target_area"] = np.array(state.data.target_area, np.float64)[:n]
        fields = {k: np.asarray(v)[:n].copy() for k, v in inner.fields(t, C).items()}
        W = len(t.topology.wall_keys)
        rec = dict(tissue=copy, topo=t.topology, ref=ref, fields=fields,
                   t0=float(state.data.time), chem_start=np.array(state.data.chem)[:n],
                   wall_start=np.array(state.data.wall_chem)[:W], divisions=[])
        new_state, info = inner.solve(state, step, tissue)
        rec["t1"] = float(new_state.data.time)
        rec["chem_end"] = np.array(new_state.data.chem)[:n]
        self.records.append(rec)
        return new_state, info

    def on_divide(self, tissue, divisions):
        self.records[-1]["divisions"] = [(int(d.parent), int(d.daughter)) for d in divisions]
        self.inner.on_divide(tissue, divisions)


def _wall_map(old_topo, new_topo, new_pos, parent_of):
    """The linear map of :func:`jaxleaf.mechanics.topology.remap_wall_state` as lists of
    ``(new wall, new side) -> [(old wall * 2 + old side, weight)]``, from the same
    :func:`jaxleaf.mechanics.topology.wall_ancestry` (each old wall shared by length among the new
    walls lying on it; a new wall between two daughters of one parent starts empty)."""
    out = [[[], []] for _ in new_topo.wall_keys]
    for w, parts in enumerate(wall_ancestry(old_topo, new_topo, new_pos, parent_of)):
        for j, flip, frac in parts:
            for s in (0, 1):
                out[w][s].append((2 * j + (1 - s if flip else s), frac))
    return out


def record_history(sim, steps: int, max_cells: int | None = None, progress: bool = False,
                   stream=None) -> GrowthHistory:
    """Run ``sim`` (a :class:`Simulation` with a :class:`Chemistry`) for ``steps`` growth steps,
    recording each step's geometry, topology, fields, dilution and division map, and pack them at
    one common capacity (the largest the run needed) into a :class:`GrowthHistory`."""
    chem = sim.chemistry
    if not isinstance(chem, Chemistry):
        raise FitError("record_history needs a Simulation with a Chemistry (chemistry effect on)",
                       "chemistry")
    rec = _Recorder(chem)
    sim.chemistry = rec
    t = sim.tissue
    post = []
    try:
        for k in range(int(steps)):
            sim.step()
            post.append((t.topology, t.pos.copy()))
            if progress:
                (stream or sys.stderr).write(f"\rrecording growth: step {k + 1}/{steps}, "
                                             f"{t.n_cells} cells   ")
            if max_cells is not None and t.n_cells >= max_cells:
                break
    finally:
        sim.chemistry = chem
        if progress:
            (stream or sys.stderr).write("\n")
    records = rec.records
    if not records:
        raise FitError("the growth history is empty (run.steps = 0?)", "run.steps")
    return _build_history(records, post, sim.state.capacity, chem)


def _build_history(records, post, cap, chem: Chemistry) -> GrowthHistory:
    K = len(records)
    states = [pack(r["tissue"], cap) for r in records]
    big = states[0].capacity
    for s in states[1:]:
        big = big.grow(s.capacity)
    states = [s if s.capacity == big else pack(r["tissue"], big)
              for s, r in zip(states, records)]
    C, W = big.C, big.W
    n_chem = records[0]["chem_start"].shape[1]
    nw = records[0]["wall_start"].shape[-1]
    parent = np.full((K, C), C, np.int32)
    ratio = np.ones((K, C))
    maps = []
    for k, r in enumerate(records):
        n = r["tissue"].n_cells
        if k == 0:
            parent[0, :n] = np.arange(n)
            maps.append(None)
        else:
            prev = records[k - 1]
            po = list(range(prev["tissue"].n_cells)) + [p for p, _ in prev["divisions"]]
            if len(po) != n:
                raise FitError(f"growth history: step {k} has {n} cells, the division map "
                               f"gives {len(po)}", "growth")
            parent[k, :n] = po
            topo_new, pos_new = post[k - 1]
            changed = (len(po) != prev["tissue"].n_cells or
                       len(pos_new) != prev["tissue"].n_nodes)
            maps.append(_wall_map(prev["topo"], topo_new, pos_new, po) if changed else None)
        a = r["tissue"].areas()
        ref = r["ref"]
        ok = (ref > 0) & (a > 0)
        if chem.cfg.convention == "physical":
            ratio[k, :n] = np.where(ok, ref / np.where(ok, a, 1.0), 1.0)
    M = max([1] + [len(lst) for m in maps if m is not None for w in m for lst in w])
    sentinel = 2 * W
    widx = np.full((K, W, 2, M), sentinel, np.int32)
    ww = np.zeros((K, W, 2, M))
    for k, m in enumerate(maps):
        nwall = len(records[k]["topo"].wall_keys)
        if m is None:
            for s in (0, 1):
                widx[k, :nwall, s, 0] = 2 * np.arange(nwall) + s
                ww[k, :nwall, s, 0] = 1.0
            continue
        for w, sides in enumerate(m):
            for s, lst in enumerate(sides):
                for q, (j, f) in enumerate(lst):
                    widx[k, w, s, q] = j
                    ww[k, w, s, q] = f
    fields = {}
    for f in chem.model.cell_fields:
        arr = np.zeros((K, C))
        for k, r in enumerate(records):
            v = r["fields"][f]
            arr[k, : len(v)] = v
        fields[f] = jnp.asarray(arr)
    chem0 = np.zeros((C, n_chem))
    chem0[: records[0]["tissue"].n_cells] = records[0]["chem_start"]
    wall0 = np.zeros((W, 2, nw))
    wall0[: len(records[0]["wall_start"])] = records[0]["wall_start"]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    replay = Replay(states=stacked, fields=fields, parent=jnp.asarray(parent),
                    ratio=jnp.asarray(ratio), wall_idx=jnp.asarray(widx), wall_w=jnp.asarray(ww),
                    t0=jnp.asarray([r["t0"] for r in records], float),
                    t1=jnp.asarray([r["t1"] for r in records], float),
                    chem0=jnp.asarray(chem0), wall0=jnp.asarray(wall0))
    times = np.asarray([records[0]["t0"]] + [r["t1"] for r in records])
    tissues = [r["tissue"] for r in records]
    n_cells = [tissues[0].n_cells] + [tt.n_cells for tt in tissues]
    return GrowthHistory(replay=replay, tissues=tissues, times=times, n_cells=n_cells,
                         chem_end=[r["chem_end"] for r in records],
                         chem_names=tuple(tissues[0].chem_names))


def replay(model: AbstractModel, history: GrowthHistory, cfg: SolverConfig | None = None,
           adjoint: str | diffrax.AbstractAdjoint = "recursive"):
    """The chemistry replayed over a recorded history: ``(chem (K + 1, C, n), ok)``."""
    cfg = cfg or SolverConfig()
    return _predict_jit(canonical_model(model), history.replay, cfg, adjoint)


@eqx.filter_jit
def _predict_jit(model, source, cfg, adjoint):
    return source.predict(model, cfg, adjoint)
