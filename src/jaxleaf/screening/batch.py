"""One batch of a screen: its members built from the scene, run as one
:class:`jaxleaf.BatchSimulation` (or, chemistry on a fixed tissue, one solve for all), and one
result row per member. The same code runs in the client and on a Dask worker
(:func:`_run_batch_on_worker`, submitted by :func:`jaxleaf.screening.run.screen`)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from .metrics import tissue_metrics
from .spec import Member, ScreenSpec


def run_batch(spec: ScreenSpec, members: list, out: str | None = None, on_row=None) -> list:
    """Run ``members`` (one batch) and return their result rows (dicts). ``on_row(row)`` is
    called as each member finishes; with ``out``, final snapshots go to ``out/snapshots`` when
    ``spec.snapshots``. Works the same in the client and on a Dask worker."""
    from ..mechanics.batch import BatchSimulation
    from ..scene.scene import load_scene

    t0 = time.perf_counter()
    mode = spec.mode
    if mode == "auto":
        import jax

        mode = "map" if jax.default_backend() == "cpu" else "vmap"
        spec = dataclasses.replace(spec, mode=mode)
    rows = {}

    def build(make, items):
        """``make(item)`` for each (member, item); a member whose build raises gets its row."""
        done = []
        for m, x in items:
            try:
                done.append((m, make(x)))
            except Exception as e:  # noqa: BLE001  (validated up front; report, don't crash)
                rows[m.index] = _row(spec, m, f"failed: {type(e).__name__}: {e}", {}, 0, 0.0)
        return done

    loaded = build(lambda m: load_scene(spec.scene, **spec.scene_overrides(m)),
                   [(m, m) for m in members])
    scenes = [sc for _, sc in loaded]
    if loaded and _chemistry_only(scenes):  # one solve per member: no Simulation needed
        rows.update(_run_chemistry_only(spec, [m for m, _ in loaded], scenes, out, on_row))
    elif loaded:
        built = build(lambda sc: (sc, sc.simulation()), loaded)
        live = [m for m, _ in built]
        scenes, sims = [sc for _, (sc, _) in built], [sim for _, (_, sim) in built]
        if sims:
            batch = BatchSimulation(sims, mode=spec.mode)

            def finish(b, j):
                m = live[j]
                st = b.status[j]
                met = {}
                if st.status == "ok":
                    met = _metrics_or_fail(spec, b.sims[j].tissue)
                    if isinstance(met, str):
                        st.status, st.message, met = "failed", met, {}
                    elif out is not None and spec.snapshots:
                        _write_snapshot(out, m, b.sims[j].tissue)
                sc, t = scenes[j], b.sims[j].tissue
                why = ("max_cells" if sc.max_cells and t.n_cells >= sc.max_cells else "steps")
                row = _row(spec, m, st.label, met, st.steps, st.wall_s, why)
                rows[m.index] = row
                if on_row is not None:
                    on_row(row)

            batch.run([sc.steps for sc in scenes], [sc.max_cells for sc in scenes],
                      on_finish=finish)
    for r in rows.values():
        r.setdefault("wall_s", time.perf_counter() - t0)
    return [rows[m.index] for m in members]


def _chemistry_only(scenes) -> bool:
    """Chemistry on a fixed tissue (no mechanics, growth, division or yielding) with one tissue
    geometry for all members: one vmapped solve instead of growth steps."""
    s0 = scenes[0]
    if not s0.enabled("chemistry") or s0.mechanics_options() is not None:
        return False
    if s0.topology_options() is not None or s0.growth_rule() is not None:
        return False
    t0 = s0.tissue
    return all(np.array_equal(s.tissue.pos, t0.pos) and s.tissue.cells == t0.cells
               for s in scenes[1:])


def _run_chemistry_only(spec, members, scenes, out, on_row) -> dict:
    """``run.steps * chemistry.rd_dt`` integrated in one solve per member (all members in one
    program); agrees with the stepwise run to solver tolerance (a fixed geometry has no
    dilution). ``chemistry.max_steps`` then bounds the steps of the whole solve."""
    import jax.numpy as jnp

    from ..mechanics.batch import integrate_batch
    from ..tissue.packing import pack, unpack_into

    t_start = time.perf_counter()
    tissues = [sc.initial_tissue() for sc in scenes]
    time0 = float(tissues[0].time)
    chems = [sc.chemistry(t) for sc, t in zip(scenes, tissues)]
    dtype = jnp.float32 if scenes[0].data["run"]["dtype"] == "float32" else jnp.float64
    state = pack(tissues[0], None, dtype, headroom=1.0)  # fixed tissue
    C = state.graph.cell_mask.shape[0]
    Wc = state.data.wall_chem.shape
    chem = np.zeros((len(members),) + state.data.chem.shape)
    wchem = np.zeros((len(members),) + Wc)
    for i, t in enumerate(tissues):
        chem[i, : t.n_cells] = t.chem
        if t.n_wall_chem:
            wchem[i, : len(t.topology.wall_keys)] = t.wall_chem_array()
    fields = [c.fields(t, C) for c, t in zip(chems, tissues)]
    fields = {k: np.stack([np.asarray(f[k]) for f in fields]) for k in fields[0]}
    c0 = chems[0]
    cfg = c0.cfg
    t1 = [float(t.time) + sc.steps * c.rd_dt for t, sc, c in zip(tissues, scenes, chems)]
    if len(set(t1)) > 1:  # run.steps / rd_dt screened: end times differ
        t1v = None
    else:
        t1v = t1[0]
    rows = {}
    if t1v is None:
        groups = {}
        for i, v in enumerate(t1):
            groups.setdefault(v, []).append(i)
    else:
        groups = {t1v: list(range(len(members)))}
    for tv, idx in groups.items():
        sol = integrate_batch([chems[i].model for i in idx], state, tv, t0=time0,
                              chem=chem[idx], wall_chem=wchem[idx],
                              fields={k: v[idx] for k, v in fields.items()}, mode=spec.mode,
                              solver=cfg.solver, rtol=cfg.rtol, atol=cfg.atol,
                              max_steps=cfg.max_steps, convention=cfg.convention, dt0=c0.dt0)
        ok = np.asarray(sol.ok)
        sc_chem, sc_w = np.asarray(sol.chem), np.asarray(sol.wall_chem)
        wall = (time.perf_counter() - t_start) / len(members)
        for k, i in enumerate(idx):
            m, t = members[i], tissues[i]
            steps = scenes[i].steps
            if ok[k]:
                import equinox as eqx

                st = eqx.tree_at(lambda s: (s.data.chem, s.data.wall_chem, s.data.time), state,
                                 (jnp.asarray(sc_chem[k]), jnp.asarray(sc_w[k]),
                                  jnp.asarray(tv, state.data.time.dtype)))
                unpack_into(st.data, t)
                t.step = int(t.step) + steps
                met = _metrics_or_fail(spec, t)
                status = met if isinstance(met, str) else "ok"
                met = {} if isinstance(met, str) else met
                if status == "ok" and out is not None and spec.snapshots:
                    _write_snapshot(out, m, t)
            else:
                import diffrax

                res = diffrax.RESULTS[_member_result(sol, k)]
                bad = ~np.isfinite(sc_chem[k][: t.n_cells])
                status = (f"failed: ChemistryError: chemistry solve failed over t = "
                          f"{time0:g} .. {tv:g}: {res or 'non-finite values'}"
                          + (f"; non-finite values in cells "
                             f"{sorted(set(np.nonzero(bad)[0].tolist()))[:10]}"
                             if bad.any() else "")
                          + "; try solver='kvaerno5' (stiff), a larger max_steps or smaller rates")
                met, steps = {}, 0
            row = _row(spec, m, status, met, steps, wall, "steps")
            rows[m.index] = row
            if on_row is not None:
                on_row(row)
    return rows


def _member_result(sol, k):
    import jax

    return jax.tree.map(lambda x: x[k], sol.result)


def _metrics_or_fail(spec, tissue):
    try:
        return tissue_metrics(tissue, spec.metrics, spec.user_metrics, spec.search_path)
    except Exception as e:  # noqa: BLE001  (a user metric's failure is that member's status)
        return f"failed: metric: {type(e).__name__}: {e}"


#: Why a member stopped (the ``stopped`` column): its cell limit, its step count, or a failure.
STOPPED = ("max_cells", "steps", "failed")


def _row(spec, m: Member, status: str, metrics: dict, steps: int, wall_s: float,
         stopped: str | None = None) -> dict:
    row = {"member": m.index}
    row.update(dict(m.params))
    row["seed"] = m.seed
    row["status"] = status.replace("\n", " ")
    row["stopped"] = stopped if status == "ok" and stopped else "failed"
    row["steps"] = int(steps)
    row.update(metrics)
    row["wall_s"] = float(wall_s)
    return row


def stopped_warning(rows: list) -> str | None:
    """A warning when the members that finished stopped for different reasons (some at their
    cell limit, some at their step count): their final tissues differ in size, so metrics of
    shape mix size with shape. ``None`` when they all stopped alike."""
    counts = {}
    for r in rows:
        if r.get("status") == "ok" and r.get("stopped") in ("max_cells", "steps"):
            counts[r["stopped"]] = counts.get(r["stopped"], 0) + 1
    if len(counts) < 2:
        return None
    return (f"members stopped for different reasons ({counts['max_cells']} at run.max_cells, "
            f"{counts['steps']} after run.steps): their tissues differ in size, so compare "
            "metrics with care (the table's 'stopped' column says which)")


def _write_snapshot(out, m: Member, tissue) -> None:
    from ..io.snapshot import write_snapshot

    d = Path(out) / "snapshots"
    d.mkdir(parents=True, exist_ok=True)
    extra = {"seed": np.asarray(m.seed), "member": np.asarray(m.index)}
    write_snapshot(d / f"{m.index:06d}.npz", tissue, extra=extra)


def _run_batch_on_worker(x64: bool, spec: ScreenSpec, members: list, out: str | None) -> list:
    """:func:`run_batch` on a Dask worker, in the client's precision (``x64``): a worker process
    never ran ``jaxleaf``'s entry point nor the user's :func:`jaxleaf.enable_x64`, and its rows
    must equal the ones the client would compute."""
    if x64:
        from ..precision import enable_x64

        enable_x64()
    return run_batch(spec, members, out)


__all__ = ["STOPPED", "run_batch", "stopped_warning"]
