"""The device side of a :class:`jaxleaf.BatchSimulation`: the members' stacked states and where
they live (:class:`_Mesh`: one device, or the batch axis sharded over a 1-D mesh), the batched
kernels (the grow loop, the chemistry solve, housekeeping and energy over the members, as
``vmap`` or ``lax.map``) and the host-side row updates of the stacked states. Split from
:mod:`jaxleaf.mechanics.batch` (which re-exports the public names); see its docstring for the
design.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .geometry import cell_areas
from .loop import grow_loop


# ----------------------------------------------------------------------------- helpers
def _pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def stack_trees(trees: list):
    """Stack pytrees of equal structure along a new leading axis (device arrays, weak types kept:
    a weakly typed ``MechParams`` scalar must stay weak, or a float32 run would promote)."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def _stack_states(states: list, sharding=None, host: bool = False):
    """Stack member states on the host (one transfer per leaf, not one per member and leaf);
    ``host``: keep the stacked numpy arrays on the host (a host-resident batch, :func:`fetch`)."""
    leaves = [jax.tree.leaves(s) for s in states]
    treedef = jax.tree.structure(states[0])
    out = [np.stack([np.asarray(lv[k]) for lv in leaves]) for k in range(len(leaves[0]))]
    return jax.tree.unflatten(treedef, out if host else jax.device_put(out, sharding))


def fetch(tree):
    """Every array leaf of ``tree`` as numpy, one ``np.asarray`` per leaf: on the CPU backend a
    view of a ready array (read-only: copy before writing), and numpy leaves as they are. (Per
    leaf it costs about what ``jax.device_get`` does; a host-resident batch saves by fetching
    only the loops' outputs: benchmarks/README.md, "A warm worker's host work".)"""
    return jax.tree.map(np.asarray, tree)


def _member(tree, j):
    return jax.tree.map(lambda x: x[j], tree)


class _Mesh:
    """A 1-D device mesh over ``jax.devices()`` sharding the batch axis (one device: a no-op)."""

    def __init__(self, devices=None, members: int | None = None):
        # By default no more devices than members (a spare slot per device would repeat work).
        self.devices = list(devices if devices is not None
                            else jax.devices()[: max(members or len(jax.devices()), 1)])
        self.n = len(self.devices)
        if self.n > 1:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            self.mesh = Mesh(np.array(self.devices), ("batch",))
            self.sharding = NamedSharding(self.mesh, PartitionSpec("batch"))
        else:
            self.mesh = self.sharding = None

    def put(self, tree):
        """Every batched array leaf of ``tree`` sharded over the mesh (one device: unchanged).
        The kernels' outputs may come back with other shardings than their inputs; without
        this, each new combination of input shardings recompiles the kernel."""
        if self.sharding is None:
            return tree
        sh = self.sharding

        def one(x):
            if not isinstance(x, jax.Array) or not x.ndim or x.sharding.is_equivalent_to(
                    sh, x.ndim):
                return x
            return jax.device_put(x, sh)

        return jax.tree.map(one, tree)

    def layout(self, items: list, width: int) -> list:
        """``items`` padded to ``width`` (a multiple of the device count) by repeating the first
        (spare slots), then dealt round the devices: device k, which holds the k-th contiguous
        block, gets items k, k + n, k + 2n, ..., so neighbouring members of a screen (a grid's
        neighbouring parameters, similar costs) go to different devices, whose ``lax.map``s then
        take about equally long. One device: only padded."""
        items = list(items) + [items[0]] * (width - len(items))
        n = self.n
        return items if n == 1 else [items[j] for k in range(n) for j in range(k, width, n)]

    def width(self, n_active: int, current: int = 0) -> int:
        """Batch width for ``n_active`` running members: all of them at first (``current`` 0),
        later the next power of two once that is narrower than ``current``; a multiple of the
        device count."""
        # (a batch of two keeps its width: a new compile costs more than the spare slot)
        w = n_active if not current or current <= 2 else min(current, _pow2(n_active))
        return -(-max(w, 1) // self.n) * self.n


# ----------------------------------------------------------------------------- kernels
MODES = ("vmap", "map")


def _shard_map(g, mesh):
    from jax.sharding import PartitionSpec

    spec = PartitionSpec("batch")
    sm = getattr(jax, "shard_map", None)
    if sm is not None:
        # check_vma off: diffrax's and our while loops start from unvarying (replicated)
        # constants and carry varying values; every leaf in and out is split by members.
        return sm(g, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    from jax.experimental.shard_map import shard_map  # jax < 0.7

    return shard_map(g, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)


def _over_members(f, xs, mode, mesh=None):
    """``f`` over the leading axis of ``xs``: ``"vmap"`` (lock-step, the accelerator choice) or
    ``"map"`` (one member after another inside one compiled program: no lock-step waste and no
    batched gathers; on a CPU the two cost about the same per member, see benchmarks/screen.py).
    ``mesh``: a 1-D ``("batch",)`` device mesh (static) over which the leading axis is sharded;
    ``"map"`` then runs one ``lax.map`` per device over that device's members, in parallel."""
    if mode == "vmap":
        return jax.vmap(f)(*xs)
    if mode == "map":
        def mapped(*xs):
            return jax.lax.map(lambda a: f(*a), xs)

        return mapped(*xs) if mesh is None else _shard_map(mapped, mesh)(*xs)
    raise ValueError(f"unknown batch mode {mode!r}; choose one of {', '.join(MODES)}")


@functools.partial(jax.jit, static_argnames=("ham", "opts", "mode", "mesh"))
def _loop_batch(states, ham, rules, params, base_keys, steps, base_areas, max_steps, max_sweeps,
                min_sweeps, yield_thr, partials, opts, mode="vmap", mesh=None):
    """:func:`jaxleaf.mechanics.loop.grow_loop` over the members (``opts``: its static keywords as a
    tuple of pairs): each member runs until its own host event, a member with ``max_steps`` 0
    does nothing."""
    kw = dict(opts)

    def one(state, rule, p, k, s, b, n, y, part):
        return grow_loop(state, ham, rule, p, k, s, b, n, max_sweeps, min_sweeps, y, part, **kw)

    return _over_members(one, (states, rules, params, base_keys, steps, base_areas, max_steps,
                               yield_thr, partials), mode, mesh)


@eqx.filter_jit
def _solve_batch(models, states, fields, cfg, rd_dt, dt0, dilution, mode="vmap", mesh=None):
    from ..chemistry.solver import chemistry_stage

    def one(m, s, f, rd):
        return chemistry_stage(m, s.graph, s.data, f, cfg, rd, dt0, dilution)

    return _over_members(one, (models, states, fields, rd_dt), mode, mesh)


@eqx.filter_jit
def _energy_batch(ham, states, params):
    return jax.vmap(lambda s, p: ham.energy(s, p))(states, params)


@eqx.filter_jit
def _housekeep_batch(rules, states, base_areas):
    def one(rule, state, base):
        hk = rule(state, cell_areas(state), base)
        state = eqx.tree_at(lambda s: (s.data.target_area, s.data.cell_type), state,
                            (hk.target_area, hk.cell_type))
        return state, hk.divide

    return eqx.filter_vmap(one)(rules, states, base_areas)


# Row updates of the device batch are done on the host: one copy of each leaf there and back,
# and no compiled program. As jitted scatters they compiled once per capacity level and row
# count (19 programs in an 8-member screen to 32 cells; ~0.3 s each to lower and load from the
# persistent cache in a warm process), more than the copies cost (benchmarks/README.md, "Warm
# screens"). A host-resident batch (``sharding`` None: one CPU device, BatchSimulation._host)
# is not put back at all: the programs take its numpy leaves, the C++ call path places them
# (a call with 47 numpy leaves 0.10 ms, one jax.device_put of them 2.8 ms:
# benchmarks/results/host_transfers.jsonl), and they are copied before a write, never written
# in place (the device may alias a buffer it was given).
def _put(out: list, treedef, sharding):
    return jax.tree.unflatten(treedef, out if sharding is None else jax.device_put(out, sharding))


def _copy_rows(batch, dst, src, sharding):
    """Rows ``dst`` of every leaf := rows ``src`` (spare slots repeat a running member)."""
    leaves, treedef = jax.tree.flatten(batch)
    out = []
    for a in leaves:
        a = np.array(a)  # a writable copy
        a[dst] = a[src]
        out.append(a)
    return _put(out, treedef, sharding)


def _set_rows(batch, rows: dict, sharding):
    """Rows ``j`` of every leaf := the leaves of the state ``rows[j]``."""
    leaves, treedef = jax.tree.flatten(batch)
    idx = np.array(list(rows), np.intp)
    new = [jax.tree.leaves(rows[j]) for j in idx]
    out = []
    for k, a in enumerate(leaves):
        a = np.array(a)  # a writable copy
        a[idx] = np.stack([np.asarray(r[k], a.dtype) for r in new])
        out.append(a)
    return _put(out, treedef, sharding)


def _dynamic_host(batch) -> tuple:
    """``(pos, target_area, cell_type, he_stiffness, he_base_length)`` of every row, as numpy
    (whole arrays; indexing device arrays row by row compiled a slice program per shape)."""
    d = batch.data
    return fetch((d.pos, d.target_area, d.cell_type, d.he_stiffness, d.he_base_length))
