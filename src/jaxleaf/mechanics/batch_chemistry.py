"""Chemistry in batches: :func:`chemistry_step`, the solve of one :class:`jaxleaf.BatchSimulation`
step, and chemistry-only screens on one fixed tissue, :func:`integrate_batch`, one
:func:`jaxleaf.chemistry.solver.integrate`-style solve over many parameter sets in one program
(split from :mod:`jaxleaf.mechanics.batch`, which re-exports it)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..arrays import AnyArray, Float, Scalar
from ..tissue.packing import TissueState
from .batch_device import _member, _Mesh, _over_members, _solve_batch, stack_trees
from .batch_members import FAILED


# ----------------------------------------------------------------------------- batch steps
def chemistry_step(bs, batch, slots, first, run, bad, infos):
    """The chemistry solve of one batch step (:meth:`jaxleaf.BatchSimulation.step`, ``bs``) for
    the members in ``slots``: :func:`jaxleaf.chemistry.solver.chemistry_stage` vmapped over the
    stacked (graph, data), with the checks and fields of :meth:`Chemistry.solve` per member, and
    a failed member frozen with its diagnosis. Returns the batch with the new data (chemicals,
    times, dilution reference areas)."""
    from ..chemistry.solver import ChemistryError, canonical_model, check_reference

    chems = [bs.sims[m].chemistry for m in slots]
    c0 = chems[0]
    C = bs.capacity.C
    dt = np.dtype(bs.dtype)
    models = bs.stacked("models",
                           lambda: stack_trees([canonical_model(c.model) for c in chems]))
    refs = np.asarray(batch.data.ref_area) if c0.dilution else None
    fields = []
    for j, m in enumerate(slots):  # as Chemistry.solve checks them
        t = bs.sims[m].tissue
        if refs is not None:
            try:
                check_reference(refs[j], t.n_cells, t.step)
            except ChemistryError as e:  # no silent "no dilution": the member fails
                if m in run and m not in bad:
                    bs.freeze(m, FAILED, f"ChemistryError: {e}")
                    bad.add(m)
        fields.append({k: np.asarray(v) for k, v in c0.fields(t, C).items()})
    fields = {k: jnp.asarray(np.stack([f[k] for f in fields])) for k in fields[0]}
    rd = jnp.asarray(np.array([c.rd_dt for c in chems], dt))
    dt0 = None if c0.dt0 is None else jnp.asarray(c0.dt0, dt)
    with jax.named_scope("chemistry"):
        put = bs.member_mesh.put
        data, sol, chem0 = _solve_batch(put(models), put(batch), put(fields), c0.cfg, put(rd),
                                        dt0, c0.dilution, bs.mode, bs.member_mesh.mesh)
    ok = np.asarray(sol.ok)
    nsteps, nrej = np.asarray(sol.num_steps), np.asarray(sol.num_rejected)
    for m in run:
        if m in bad:
            continue
        j = first[m]
        c = bs.sims[m].chemistry
        if not ok[j]:
            t = bs.sims[m].tissue
            try:
                # as jax arrays: a host-resident batch holds numpy rows, whose indexing
                # would not clamp the padding's sentinels as the diagnosis's gathers do
                row = jax.tree.map(jnp.asarray, _member(batch, j))
                s0 = eqx.tree_at(lambda s: s.data.chem, row, chem0[j])
                msg = c.diagnose(s0, {k: v[j] for k, v in fields.items()}, _member(sol, j),
                                 t.step, t)
            except Exception as e:  # noqa: BLE001  (the diagnosis must not hide the failure)
                msg = f"chemistry solve failed at step {t.step} ({type(e).__name__}: {e})"
            bs.freeze(m, FAILED, f"ChemistryError: {msg}")
            bad.add(m)
            continue
        infos[m] = {"ode_steps": int(nsteps[j]), "ode_rejected": int(nrej[j])}
    return TissueState(batch.graph, data)


# ----------------------------------------------------------------------------- chemistry only
@eqx.filter_jit
def _integrate_many(models, state, fields, chem, wall_chem, t0, t1, dt0, cfg, mode, shared,
                    mesh=None):
    from ..chemistry.solver import _diffeqsolve, make_context

    def one(model, f, c, w):
        ctx = make_context(model, state, fields if shared else f)
        return _diffeqsolve(model, ctx, (c, w), t0, t1, cfg, dt0)

    dummy = jnp.zeros(chem.shape[0])
    return _over_members(one, (models, dummy if shared else fields, chem, wall_chem), mode, mesh)


def integrate_batch(models, state: TissueState, t1: Scalar, *, t0: Scalar = 0.0,
                    chem: Float[AnyArray, "*B C n_chem"] | None = None,
                    wall_chem: Float[AnyArray, "*B W 2 nw"] | None = None,
                    fields: dict[str, Float[AnyArray, "*B C"]] | None = None,
                    mode: str = "vmap", solver: str = "tsit5",
                    rtol: float = 1e-6, atol: float = 1e-8, max_steps: int = 4096,
                    convention: str = "physical", dt0=None, devices=None):
    """:func:`jaxleaf.chemistry.solver.integrate` over many parameter sets of one model on one fixed
    tissue, as a single compiled program.

    Args:
        models: a model whose parameter leaves have a leading batch axis (:func:`stack_trees`
            of models), or a list of models (stacked here).
        state: the shared tissue (geometry, walls); not batched.
        chem, wall_chem: initial values, ``(B, C, n_chem)`` / ``(B, W, 2, nw)``, or unbatched
            (shared; default the state's).
        fields: the model's per-cell fields, ``(C,)`` shared or ``(B, C)`` per member.
        mode: ``"vmap"`` (lock-step; the accelerator choice) or ``"map"`` (one solve after
            another inside the program; on a CPU with spread rates often faster).
        devices: devices to shard the members over (default ``jax.devices()``, at most one per
            member); the batch is padded to a multiple of their number by repeating member 0.
    Returns:
        a :class:`ChemSolution` with a leading batch axis (``ok`` per member).
    """
    from ..chemistry.solver import SolverConfig, canonical_model

    if isinstance(models, (list, tuple)):
        models = stack_trees([canonical_model(m) for m in models])
    else:
        models = canonical_model(models)
    B = int(jax.tree.leaves(models)[0].shape[0])
    cfg = SolverConfig(solver=solver, rtol=float(rtol), atol=float(atol),
                       max_steps=int(max_steps), convention=convention)
    dt = state.data.pos.dtype
    chem = state.data.chem if chem is None else jnp.asarray(chem, dt)
    wall_chem = state.data.wall_chem if wall_chem is None else jnp.asarray(wall_chem, dt)
    if chem.ndim == 2:
        chem = jnp.broadcast_to(chem, (B,) + chem.shape)
    if wall_chem.ndim == 3:
        wall_chem = jnp.broadcast_to(wall_chem, (B,) + wall_chem.shape)
    fields = {k: jnp.asarray(v, dt) for k, v in (fields or {}).items()}
    shared = all(v.ndim == 1 for v in fields.values())
    if not shared:
        fields = {k: (jnp.broadcast_to(v, (B,) + v.shape) if v.ndim == 1 else v)
                  for k, v in fields.items()}
    mesh = _Mesh(devices, B)
    if mesh.n > 1:
        # Slot j runs member order[j]; spare slots repeat member 0 (results dropped); back[m]:
        # member m's (first) slot.
        order = np.asarray(mesh.layout(range(B), mesh.width(B)))
        back = jnp.asarray(np.unique(order, return_index=True)[1])
        order = jnp.asarray(order)

        def take(x):
            return mesh.put(jnp.take(x, order, axis=0))

        models, chem, wall_chem = jax.tree.map(take, (models, chem, wall_chem))
        if not shared:
            fields = jax.tree.map(take, fields)
    sol = _integrate_many(models, state, fields, chem, wall_chem, jnp.asarray(t0, dt),
                          jnp.asarray(t1, dt), None if dt0 is None else jnp.asarray(dt0, dt),
                          cfg, mode, shared, mesh.mesh)
    return jax.tree.map(lambda x: jnp.take(x, back, axis=0), sol) if mesh.n > 1 else sol


__all__ = ["chemistry_step", "integrate_batch"]
