"""Batched simulation (jaxleaf.mechanics.batch): members run together equal the same members run
alone.

Equality is bit for bit. The reference runs below are ``Simulation(..., capacity=CAP)`` at the
batch's capacity, which the batch never grows (checked); since the Metropolis draws are per node
id the capacity no longer matters (tests/mechanics/test_padding_independence.py runs members
alone and in batches at other capacities).
"""

import numpy as np
import pytest

import jaxleaf
from jaxleaf import Capacity, Simulation
from jaxleaf.mechanics.batch import BatchSimulation, integrate_batch, stack_trees

CAP = Capacity(N=128, E=256, C=16, W=64, G=32, S=32, Sc=64, P=512, B=64, Sm=8)

GROW = {
    "tissue": {"start": "one_cell"},
    "effects": {"enabled": ["area", "wall_springs", "growth", "division", "yielding"]},
    "mechanics": {"lambda_length": 100.0, "max_sweeps": 200},
    "growth": {"cell_expansion_rate": 40.0},
    "run": {"steps": 26, "seed": 1},
    "output": {"pictures": False},
}

CHEM = {
    "tissue": {"start": "grid", "nx": 3, "ny": 3},
    "effects": {"enabled": ["chemistry"]},
    "chemistry": {"model": "venation", "rd_dt": 10.0, "max_steps": 64},
    "model": {"leaf_tip_source": 0.1},
    "run": {"steps": 3},
}


def scene(base, **ov):
    return jaxleaf.load_scene(base, **ov)


def chem_members():
    """The CHEM tissue packed, and three venation models, the last too stiff for 64 steps."""
    sc = scene(CHEM)
    t = sc.initial_tissue()
    chem = sc.chemistry(t)
    models = [chem.model.from_params({"D": [d, 0.0], "leaf_tip_source": 0.1})
              for d in (0.01, 0.05, 1e7)]
    return jaxleaf.pack(t), models


def alone(sc, capacity):
    """The member run as a plain Simulation at the batch capacity."""
    t = sc.initial_tissue()
    chem = sc.chemistry(t)
    sim = Simulation(t, params=sc.mech_params(), mechanics=sc.mechanics_options(),
                     topology=sc.topology_options(), housekeeping=sc.housekeeping(chem),
                     chemistry=chem, seed=sc.seed, capacity=capacity)
    sim.run(sc.steps, max_cells=sc.max_cells)
    return sim


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_batched_growth_equals_alone():
    members = [{"run.seed": 1},
               {"run.seed": 2, "growth.cell_expansion_rate": 60.0,
                "mechanics.rel_perimeter_stiffness": 1.0}]
    scenes = [scene(GROW, **m) for m in members]
    b = BatchSimulation([s.simulation() for s in scenes], capacity=CAP)
    b.run(GROW["run"]["steps"])
    assert b.capacity == CAP, "the capacity grew: enlarge CAP for a same-capacity comparison"
    assert [st.label for st in b.status] == ["ok"] * 2
    assert max(b.sims[m].tissue.n_cells for m in range(2)) > 1, "no division happened"
    for m, sc in enumerate(scenes):
        ref = alone(sc, CAP)
        got = b.sims[m].tissue
        assert ref.capacity == CAP
        assert got.cells == ref.tissue.cells
        np.testing.assert_array_equal(got.pos, ref.tissue.pos)
        np.testing.assert_array_equal(got.cell["target_area"], ref.tissue.cell["target_area"])
        assert got.step == ref.tissue.step
        assert [r["sweeps"] for r in b.records[m]] == [
            r["sweeps"] for r in _records(sc, CAP)]


@pytest.mark.slow  # ~2 min of compiles on the 2-core machine: make test-slow
def test_map_batch_keeps_width_as_members_stop_and_equals_alone():
    """Members stopping at different steps: a "map" batch keeps its width (the stopped slots run
    no step, one program per capacity level) and every member still equals its run alone."""
    scenes = [scene(GROW, **{"run.seed": s, "run.steps": n}) for s, n in ((1, 8), (2, 26),
                                                                           (3, 16))]
    b = BatchSimulation([s.simulation() for s in scenes], capacity=CAP, mode="map")
    widths = []
    b.run([s.steps for s in scenes], callback=lambda bb, r: widths.append(len(bb._slots)))
    assert b.capacity == CAP and [st.label for st in b.status] == ["ok"] * 3
    assert set(widths) == {3} and b.n_rebuilds == 1
    for m, sc in enumerate(scenes):
        ref = alone(sc, CAP)
        got = b.sims[m].tissue
        assert got.step == sc.steps == ref.tissue.step and got.cells == ref.tissue.cells
        np.testing.assert_array_equal(got.pos, ref.tissue.pos)


def _records(sc, cap):
    t = sc.initial_tissue()
    sim = Simulation(t, params=sc.mech_params(), mechanics=sc.mechanics_options(),
                     topology=sc.topology_options(), housekeeping=sc.housekeeping(), seed=sc.seed,
                     capacity=cap)
    return sim.run(sc.steps)


@pytest.mark.slow  # 16-30 s: moved out of the default tier to keep it under 10 minutes
def test_diverged_member_is_frozen_and_others_finish():
    scenes = [scene(GROW, **{"run.seed": s}) for s in (1, 2)]
    sims = [s.simulation() for s in scenes]
    sims[1].tissue.pos[0] = np.nan  # poisoned positions: must not stall or poison member 0
    b = BatchSimulation(sims, capacity=CAP)
    b.run(GROW["run"]["steps"])
    assert b.status[0].label == "ok" and b.status[1].label == "diverged"
    assert b.status[1].steps == 0
    np.testing.assert_array_equal(b.sims[0].tissue.pos, alone(scenes[0], CAP).tissue.pos)


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_failed_chemistry_member_reported_others_equal_alone():
    Ds = ([0.01, 0.0], [1e7, 0.0], [0.1, 0.0])  # the middle one is far too stiff for Tsit5
    scenes = [scene(CHEM, **{"model.D": d}) for d in Ds]
    b = BatchSimulation([s.simulation() for s in scenes])
    b.run(3)
    assert b.status[0].label == "ok" and b.status[2].label == "ok"
    st = b.status[1]
    assert st.status == "failed" and "ChemistryError" in st.message
    assert "maximum number of solver steps" in st.message and st.steps == 0
    for m in (0, 2):
        ref = alone(scenes[m], b.capacity)
        np.testing.assert_array_equal(b.sims[m].tissue.chem, ref.tissue.chem)
        assert b.sims[m].tissue.time == ref.tissue.time


def test_member_without_dilution_reference_fails_not_silently_undiluted():
    sims = [scene(CHEM).simulation() for _ in range(2)]
    assert sims[1].chemistry.dilution
    sims[1].tissue.ref_area = None  # as if never bound to its initial tissue
    b = BatchSimulation(sims)
    b.run(2)
    assert b.status[0].label == "ok"
    st = b.status[1]
    assert st.status == "failed" and "no dilution reference areas" in st.message


@pytest.mark.parametrize("mode", ["vmap", pytest.param("map", marks=pytest.mark.slow)])
def test_integrate_batch_equals_integrate(mode):
    from jaxleaf.chemistry.solver import integrate

    state, models = chem_members()
    sol = integrate_batch(models, state, 20.0, mode=mode, max_steps=64)
    assert np.asarray(sol.ok).tolist() == [True, True, False]
    for k in range(2):
        ref = integrate(models[k], state, 20.0, max_steps=64)
        np.testing.assert_allclose(np.asarray(sol.chem[k]), np.asarray(ref.chem),
                                   rtol=1e-12, atol=1e-15)
    stacked = stack_trees(models[:2])
    sol2 = integrate_batch(stacked, state, 20.0, mode=mode, max_steps=64)
    np.testing.assert_array_equal(np.asarray(sol2.chem), np.asarray(sol.chem[:2]))


def test_incompatible_members_rejected():
    a = scene(GROW).simulation()
    b = scene(GROW, **{"mechanics.criterion": "per_node"}).simulation()
    with pytest.raises(ValueError, match="static configuration"):
        BatchSimulation([a, b])


_SHARDED = r"""
import json, sys
import numpy as np
import jax
import jaxleaf
jaxleaf.enable_x64()
from jaxleaf.mechanics.batch import BatchSimulation, integrate_batch
sys.path[:0] = [sys.argv[1], sys.argv[2]]  # the test file's folder and tests/ (helpers)
from test_batch import CAP, GROW, chem_members, scene

assert len(jax.devices()) == 2, jax.devices()
members = [{"run.seed": s} for s in (1, 2, 3)]
out = {}
for mode in ("vmap", "map"):
    for name, devs in (("sharded", None), ("one", jax.devices()[:1])):
        b = BatchSimulation([scene(GROW, **m).simulation() for m in members], capacity=CAP,
                            devices=devs, mode=mode)
        b.run(GROW["run"]["steps"])
        out[mode + " " + name] = {
            "width": int(b._batch.data.pos.shape[0]),
            # one CPU device: a host-resident batch (numpy rows, BatchSimulation._host)
            "shards": (len(b._batch.data.pos.sharding.device_set)
                       if hasattr(b._batch.data.pos, "sharding") else 1),
            "status": [st.label for st in b.status],
            "pos": [s.tissue.pos.tolist() for s in b.sims],
            "cells": [s.tissue.n_cells for s in b.sims]}
# a batch of one member uses one device (no spare slot repeating it)
b = BatchSimulation([scene(GROW).simulation()], capacity=CAP)
out["single width"] = int(b._mesh.n)
# chemistry-only: three members (padded to four over two devices), a failing one included
state, models = chem_members()
for mode in ("vmap", "map"):
    for name, devs in (("sharded", None), ("one", jax.devices()[:1])):
        sol = integrate_batch(models, state, 20.0, mode=mode, max_steps=64, devices=devs)
        out["chem " + mode + " " + name] = {
            "chem": np.asarray(sol.chem).tolist(), "ok": np.asarray(sol.ok).tolist(),
            "steps": np.asarray(sol.num_steps).tolist(),
            "shards": len(sol.chem.sharding.device_set)}
print(json.dumps(out))
"""


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_batch_sharded_over_two_devices_equals_one_device(tmp_path):
    """Several local devices: the batch axis is sharded over a 1-D mesh (two forced host
    devices here, in a subprocess since the device count is fixed at start-up), in both modes
    (``map``: one ``lax.map`` per device) and for chemistry-only batches (three members padded
    to four); the members' results are the same as on one device, the width a multiple of the
    device count, and a batch of one member stays on one device."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, str(script), str(Path(__file__).parent),
                        str(Path(__file__).parents[1])], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for mode in ("vmap", "map"):  # map: one lax.map per device (shard_map)
        sh, one = out[f"{mode} sharded"], out[f"{mode} one"]
        assert sh["shards"] == 2 and one["shards"] == 1
        assert sh["width"] % 2 == 0 and sh["width"] >= 3
        assert sh["status"] == one["status"] == ["ok"] * 3
        assert sh["cells"] == one["cells"] and max(sh["cells"]) > 1
        for a, b in zip(sh["pos"], one["pos"]):
            np.testing.assert_allclose(np.array(a), np.array(b), rtol=0, atol=1e-9)
    assert out["single width"] == 1
    for mode in ("vmap", "map"):
        sh, one = out[f"chem {mode} sharded"], out[f"chem {mode} one"]
        assert sh["shards"] == 2 and one["shards"] == 1
        assert sh["ok"] == one["ok"] == [True, True, False]  # padding dropped, failure kept
        assert sh["steps"] == one["steps"]
        np.testing.assert_array_equal(np.array(sh["chem"])[:2], np.array(one["chem"])[:2])


def test_batch_records_are_typed_and_refuse_unknown_entries():
    """A batch member's step records are :class:`BatchStepRecord` s (typed, read by name as the
    dict records were); a record assembled with an entry that is no field is refused, so
    nothing is dropped silently."""
    from jaxleaf.mechanics.records import BatchStepRecord

    rec = BatchStepRecord.from_dict(dict(step=3, time=3.0, cells=2, nodes=9, divisions=1,
                                         sweeps=4, proposals=40, accept_rate=0.5, hit_cap=False))
    assert rec["cells"] == rec.cells == 2 and rec.ode_steps is None
    assert "ode_steps" not in rec.as_dict() and rec.as_dict()["sweeps"] == 4
    with pytest.raises(TypeError, match="energy"):
        BatchStepRecord.from_dict(dict(step=1, time=1.0, cells=1, nodes=4, divisions=0,
                                       energy=0.0))
    with pytest.raises(KeyError, match="nodes"):
        BatchStepRecord.from_dict(dict(step=1, time=1.0, cells=1, divisions=0))


@pytest.mark.slow  # ~1-2 min of compiles on the 2-core machine: make test-slow
def test_host_resident_batch_equals_device_resident():
    """On one CPU device the batch's rows stay numpy arrays on the host (BatchSimulation._host:
    no per-leaf transfers); forcing them onto the device, as before, gives the same members bit
    for bit, through yields, divisions, a capacity growth (a rebuild mid-run) and a stopped
    member's slot refilled (row copies)."""
    import jax

    def run(host):
        scenes = [scene(GROW, **{"run.seed": s, "growth.cell_expansion_rate": 80.0})
                  for s in (1, 2)]
        b = BatchSimulation([s.simulation() for s in scenes], mode="vmap")
        assert b._host  # the default on a CPU
        if not host:
            b._host = False
            b._placement = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        b.run([20, 26])
        leaf = b._batch.data.pos
        assert isinstance(leaf, np.ndarray) == host
        return b

    h, d = run(True), run(False)
    assert h.n_rebuilds > 1, "no capacity growth: the rebuild path was not exercised"
    assert h.capacity == d.capacity and h.n_rebuilds == d.n_rebuilds
    for m in range(2):
        a, b = h.sims[m].tissue, d.sims[m].tissue
        assert a.cells == b.cells and a.n_cells > 1
        np.testing.assert_array_equal(a.pos, b.pos)
        np.testing.assert_array_equal(a.cell["target_area"], b.cell["target_area"])
        assert h.records[m] == d.records[m]
