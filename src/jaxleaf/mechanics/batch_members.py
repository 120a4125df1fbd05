"""The members of a :class:`jaxleaf.BatchSimulation`: their status, the static signature they must
share, and each member's host work in a batch step (its arrays into its tissue, yielding,
division, a repack), numpy only. Split from :mod:`jaxleaf.mechanics.batch` (which re-exports
:class:`MemberStatus`); ``bs`` is the batch."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..tissue.packing import Data, pack, unpack_into

RUNNING, OK, FAILED, DIVERGED = "running", "ok", "failed", "diverged"


@dataclasses.dataclass
class MemberStatus:
    """State of one member: ``status`` is "running", "ok", "failed" or "diverged"; ``message``
    says why it stopped or failed; ``steps``: growth steps done; ``wall_s``: its share of the
    batch's wall time."""

    status: str = RUNNING
    message: str = ""
    steps: int = 0
    wall_s: float = 0.0

    @property
    def label(self) -> str:
        """``ok``, ``failed: <message>`` or ``diverged`` (the screen table's status column)."""
        if self.status == FAILED:
            return f"failed: {self.message}"
        return self.status


def _signature(sim) -> tuple:
    """The static configuration the members of one batch must share."""
    chem = sim.chemistry
    csig = None
    if chem is not None:
        csig = (type(chem.model).__name__, chem.cfg, chem.dilution, chem.dt0,
                jax.tree.structure(chem.model),
                tuple(np.shape(x) for x in jax.tree.leaves(chem.model)))
    hk = sim.housekeeping
    hsig = None if hk is None else jax.tree.structure(hk)
    topo = sim.topology
    tsig = None if topo is None else (topo.division, topo.yielding)
    return (sim.mechanics, tsig, hsig, csig, np.dtype(sim.dtype).name,
            sim.tissue.n_chem, sim.tissue.n_wall_chem, sim.after_housekeeping is None)


def sync_member(bs, m: int, host: tuple, j: int) -> None:
    """Row ``j``'s positions, target areas, cell types and wall-element values (``host``: the
    batch's, as numpy, from :func:`_dynamic_host`) into member ``m``'s tissue. The element
    values too, as :meth:`Simulation._yield` does with ``unpack_into``: base lengths grow
    plastically during the relaxation, and a repack from the tissue would reset them."""
    t = bs.sims[m].tissue
    pos, ta, ct = host[0][j], host[1][j], host[2][j]
    t.pos = np.array(pos, np.float64)[: t.n_nodes]
    t.cell["target_area"] = np.array(ta, np.float64)[: t.n_cells]
    t.cell["cell_type"] = np.array(ct, np.int32)[: t.n_cells]
    k = len(t.topology.he_node)
    stiff = np.asarray(host[3][j], np.float64)[:k]
    base = np.asarray(host[4][j], np.float64)[:k]
    if t.elements or not (np.isnan(stiff).all() and np.isnan(base).all()):
        t.set_element_arrays(stiff, base)


def yield_member(bs, m: int, host: tuple, j: int):
    """Member ``m`` (row ``j``) stopped to yield: its arrays (``host``, as in
    :func:`sync_member`) into its tissue, the host yielding, and its repacked state
    (``None`` if nothing was inserted; a larger capacity than the batch's if it outgrew
    it), as numpy arrays."""
    s = bs.sims[m]
    sync_member(bs, m, host, j)
    if not s.yield_host():
        return None
    # numpy: the batch copies the row in on the host (batch_device._set_rows)
    return pack(s.tissue, bs.capacity, s.dtype, device=False)


def host_step(bs, m: int, view: Data, divide, n_done: int = 1):
    """Member ``m``'s host part after ``n_done`` growth steps on the device: its :class:`Data`
    (``view``, numpy) into its tissue, the host hook after housekeeping
    (:meth:`Simulation.run_after_housekeeping`), then :meth:`Simulation.update_topology`
    (divisions, and yielding without mechanics; with mechanics the device loop stopped for it)
    and a repack on a topology change or when the hook changed values. Returns the steps'
    records and the repacked state (numpy arrays; ``None`` if neither the topology nor the hook
    changed anything)."""
    s = bs.sims[m]
    t = s.tissue
    step = t.step
    recs = [{"step": step + 1 + i} for i in range(n_done)]
    if bs.mechanics is None:
        recs[0].update(sweeps=0, proposals=0, accept_rate=0.0, hit_cap=False)
    for i, rec in enumerate(recs[:-1]):  # before the last step's divisions
        rec.update(time=float(step + 1 + i) if s.chemistry is None else t.time,
                   cells=t.n_cells, nodes=t.n_nodes, divisions=0)
    unpack_into(view, t)
    if bs.has_housekeeping:
        t.cell["cell_type"] = np.array(view.cell_type, np.int32)[: t.n_cells]
    hooked = s.run_after_housekeeping()
    changed, divisions = s.update_topology(divide if bs.has_housekeeping else None,
                                           yielding=bs.mechanics is None)
    changed = changed or hooked
    t.step = step + n_done
    if s.chemistry is None:
        t.time = float(t.step)
    new_state = pack(t, bs.capacity, s.dtype, device=False) if changed else None
    recs[-1].update(time=t.time, cells=t.n_cells, nodes=t.n_nodes,
                    divisions=len(divisions))
    return recs, new_state


__all__ = ["MemberStatus"]
