"""The device-resident growth loop (jaxleaf.mechanics.loop): VirtualLeaf's step order, trajectories
that do not depend on how steps are cut into device calls, and errors with a location."""

import jax
import numpy as np
import pytest

import jaxleaf as jl
from jaxleaf.mechanics.energy import Hamiltonian
from jaxleaf.mechanics.growth import ConstantGrowth
from jaxleaf.mechanics.loop import CHUNK, DONE, YIELD, Partial, grow_loop
from jaxleaf.mechanics.simulate import Simulation, SimulationError
from jaxleaf.tissue.packing import pack

L_T = 3.09017


def _sim(seed=2, rate=40.0, **kw):
    return Simulation(jl.one_cell(), params=jl.MechParams(energy_threshold=1000.0), seed=seed,
                      housekeeping=ConstantGrowth(cell_expansion_rate=rate), **kw)


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_trajectory_does_not_depend_on_how_steps_are_cut_into_calls():
    """advance(n) runs up to 32 steps per device program; the same run stepped one growth step
    per call (and the batch of one) is bit-identical: the keys are per (step, sweep)."""
    a, b = _sim(), _sim()
    recs_a = []
    while len(recs_a) < 80:
        recs_a += a.advance(80 - len(recs_a))
    recs_b = [b.step() for _ in range(80)]
    assert a.tissue.n_cells == b.tissue.n_cells > 8
    np.testing.assert_array_equal(a.tissue.pos, b.tissue.pos)
    np.testing.assert_array_equal(a.tissue.cell["target_area"], b.tissue.cell["target_area"])
    for ra, rb in zip(recs_a, recs_b):
        for k in ("step", "sweeps", "proposals", "cells", "nodes", "divisions", "energy"):
            assert ra[k] == rb[k], (k, ra, rb)
    assert sum(r["divisions"] for r in recs_a) >= 7
    # some device calls ran several steps (that is the point of the loop)
    assert a.n_calls < b.n_calls


def test_yield_ends_the_device_loop_after_the_sweep_and_the_step_goes_on():
    """An element past the threshold after a sweep stops the loop at once (VirtualLeaf yields
    after every sweep, not once per growth step); the step's sweep count carries over."""
    t = jl.one_cell()
    sim = Simulation(t, params=jl.MechParams(energy_threshold=1000.0), seed=0)
    st = sim.state
    ham = Hamiltonian.from_names(("area", "wall_springs"))
    args = dict(criterion="virtualleaf", proposal="square", check_simple=True, yielding=True)

    def call(state, thr, part):
        return grow_loop(state, ham, sim.housekeeping, sim.params, jax.random.PRNGKey(0),
                         np.int32(0), np.asarray(t.base_area), np.int32(1), np.int32(50),
                         np.int32(3), np.asarray(thr), part, **args)

    # the decagon's elements are ~6.2 long: a threshold of 5 yields after the first sweep
    r = call(st, 5.0, Partial.zero())
    assert int(r.reason) == YIELD and int(r.n_steps) == 0
    assert int(r.partial.sweeps) == 1 and not bool(r.partial.pending)
    # with a high threshold the step ends after min_sweeps = 3 (criterion met at once)
    r2 = call(st, 100.0, Partial.zero())
    assert int(r2.reason) == DONE and int(r2.n_steps) == 1 and int(r2.sweeps[0]) == 3
    # resumed from the yield's partial, the step counts the sweep before the yield
    r3 = call(st, 100.0, r.partial)
    assert int(r3.n_steps) == 1 and int(r3.sweeps[0]) == 3
    # and a Simulation with that threshold (5 / L_T) inserts the nodes within its first step
    sim2 = Simulation(jl.one_cell(), params=jl.MechParams(energy_threshold=1000.0), seed=0,
                      topology=jl.TopologyOptions(yielding_threshold=5.0 / L_T))
    rec = sim2.step()
    assert rec["nodes"] == 20 and rec["step"] == 1 and sim2.n_calls == 2


def test_nonfinite_positions_stop_with_node_and_step():
    t = jl.one_cell()
    t.pos[3] = np.nan
    sim = Simulation(t, params=jl.MechParams(energy_threshold=1000.0), seed=0)
    with pytest.raises(SimulationError, match=r"step 1: node 3 "):
        sim.step()


def test_chunk_is_bounded_and_records_are_per_step():
    sim = _sim(topology=jl.TopologyOptions(division=False, yielding=False))
    recs = sim.advance(CHUNK + 5)
    assert [r["step"] for r in recs] == list(range(1, CHUNK + 6))
    assert all(r["divisions"] == 0 and r["cells"] == 1 for r in recs)
    # without divisions or yielding, 37 steps took two device calls and no repack
    assert sim.n_packs == 1
    assert sim.tissue.cell["target_area"][0] == pytest.approx(
        pack(jl.one_cell()).data.target_area[0] + 40.0 * (CHUNK + 5))
