"""A member's trajectory does not depend on its padding (issue #15): the Metropolis kernel draws
its random numbers per colour id and per node id (jaxleaf.mechanics.metropolis, "Randomness"),
so the same tissue packed at another capacity (alone, or as a batch member padded to the batch's
common capacity) relaxes, grows, divides and yields bit for bit alike, and a screen's rows do not
depend on ``batch_size``.

The relaxation, growth and batch comparisons were checked to fail on e8126df (draws over the
padded colour tables); the screen comparison was not (see its comment).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxleaf as jl
from jaxleaf import Capacity, Simulation
from jaxleaf.mechanics.batch import BatchSimulation
from jaxleaf.mechanics.metropolis import node_draws, per_id_uniform, relax


def _doubled(cap: Capacity) -> Capacity:
    return Capacity(*[2 * x for x in cap])


@pytest.mark.parametrize("partitionable", [True, False])
def test_per_id_draws_do_not_depend_on_the_count(partitionable):
    """Row ``i`` of :func:`per_id_uniform` depends on (key, i) only: the draws over ``n1`` ids are
    the first ``n1`` rows of those over ``n2 > n1``, with either setting of the threefry flag;
    so are :func:`node_draws`' proposals and acceptance draws (both proposals, both dtypes)."""
    key = jax.random.PRNGKey(7)
    ids = jax.jit(per_id_uniform, static_argnums=(1, 2, 3))  # one program per count, not per op
    draws = jax.jit(node_draws, static_argnums=(1, 2, 3, 4))
    old = jax.config.jax_threefry_partitionable
    try:
        jax.config.update("jax_threefry_partitionable", partitionable)
        b = np.asarray(ids(key, 1024, 3, jnp.float64))
        for n1 in (5, 100):
            np.testing.assert_array_equal(np.asarray(ids(key, n1, 3, jnp.float64)),
                                          b[:n1])
        assert b.min() >= 0 and b.max() < 1 and len(np.unique(b)) == b.size
        if partitionable:  # (the flag only changes which numbers; checked above)
            for dtype, proposal in ((jnp.float64, "square"), (jnp.float32, "disk")):
                (da, ua), (db, ub) = (draws(key, n, dtype, 0.5, proposal) for n in (7, 300))
                assert da.dtype == ua.dtype == dtype
                np.testing.assert_array_equal(np.asarray(da), np.asarray(db)[:7])
                np.testing.assert_array_equal(np.asarray(ua), np.asarray(ub)[:7])
    finally:
        jax.config.update("jax_threefry_partitionable", old)


def test_flat_threefry_draw_is_prefix_stable_with_the_default_flag():
    """What the engine no longer relies on, recorded: with ``jax_threefry_partitionable`` on (the
    default of the jax in use) a flat ``uniform(k, (n, 2))`` is the prefix of a longer one; the
    per-id keys make the draws independent of the flag (test above)."""
    assert jax.config.jax_threefry_partitionable
    key = jax.random.PRNGKey(3)
    for n1, n2 in ((5, 64), (100, 1024)):
        a = jax.random.uniform(key, (n1, 2), jnp.float64)
        b = jax.random.uniform(key, (n2, 2), jnp.float64)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:n1])


# the square proposal is also in the growth run below (the scenes' default)
@pytest.mark.parametrize("proposal", ["disk", pytest.param("square", marks=pytest.mark.slow)])
def test_relaxation_is_the_same_at_two_capacities(proposal):
    """One tissue packed at its own capacity and at twice every size relaxes to bit-identical
    positions (the unpadded rows; T > 0, so the acceptance draws matter too), with the same
    sweep, proposal and acceptance counts and energy change."""
    t = jl.random_tissue(seed=3, n=12)
    s1 = jl.pack(t)
    s2 = jl.pack(t, cap=_doubled(s1.capacity))
    n = t.n_nodes
    # node ids and colour tables are the host tissue's at both capacities (padding after them)
    np.testing.assert_array_equal(np.asarray(s1.data.pos)[:n], np.asarray(s2.data.pos)[:n])
    G, S = s1.graph.colour_nodes.shape
    c2 = np.asarray(s2.graph.colour_nodes)
    N1, N2 = s1.data.pos.shape[0], s2.data.pos.shape[0]
    np.testing.assert_array_equal(np.where(np.asarray(s1.graph.colour_nodes) < N1,
                                           np.asarray(s1.graph.colour_nodes), -1),
                                  np.where(c2[:G, :S] < N2, c2[:G, :S], -1))
    assert (c2[G:] == N2).all() and (c2[:, S:] == N2).all()
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = jl.MechParams(T=5.0, mc_stepsize=0.4, lambda_length=1.0)
    key = jax.random.PRNGKey(11)
    r1, st1 = relax(s1, ham, p, key, 60, "fixed", proposal)
    r2, st2 = relax(s2, ham, p, key, 60, "fixed", proposal)
    a, b = np.asarray(r1.data.pos)[:n], np.asarray(r2.data.pos)[:n]
    assert np.abs(a - t.pos).max() > 0.1  # the nodes did move
    np.testing.assert_array_equal(a, b)
    for f in st1._fields:
        np.testing.assert_array_equal(np.asarray(getattr(st1, f)), np.asarray(getattr(st2, f)),
                                      err_msg=f)
    assert 0 < int(st1.accepted) < int(st1.proposals)


GROW = {
    "tissue": {"start": "one_cell"},
    "effects": {"enabled": ["area", "wall_springs", "growth", "division", "yielding"]},
    "mechanics": {"lambda_length": 100.0, "max_sweeps": 200},
    "growth": {"cell_expansion_rate": 120.0},
    "run": {"steps": 14, "seed": 1},
    "output": {"pictures": False},
}

#: capacities that hold GROW's tissue for its 14 steps without growing (checked): the growth
#: runs below compile one step program per capacity
SMALL = Capacity(N=64, E=128, C=16, W=64, G=32, S=16, Sc=32, P=256, B=32, Sm=8)
BIG = _doubled(SMALL)


def _same_tissue(a, b):
    assert a.cells == b.cells
    np.testing.assert_array_equal(a.pos, b.pos)
    for k in ("target_area", "cell_type"):
        np.testing.assert_array_equal(a.cell[k], b.cell[k])
    np.testing.assert_array_equal(a.colour, b.colour)
    assert a.step == b.step


def _sim(sc, capacity):
    t = sc.initial_tissue()
    chem = sc.chemistry(t)
    return Simulation(t, params=sc.mech_params(), mechanics=sc.mechanics_options(),
                      topology=sc.topology_options(), housekeeping=sc.housekeeping(chem),
                      chemistry=chem, seed=sc.seed, capacity=capacity)


def test_growth_run_is_the_same_at_two_capacities():
    """A growth run from one cell with divisions and yielding, at two capacity settings: the same
    tissue (rings, positions, target areas, colours) and the same per-step records."""
    sc = jl.load_scene(GROW)
    runs = []
    for cap in (SMALL, BIG):
        sim = _sim(sc, cap)
        recs = sim.run(sc.steps)
        assert sim.capacity == cap, "the capacity grew: enlarge SMALL"
        runs.append((sim, recs))
    (a, ra), (b, rb) = runs
    assert a.tissue.n_cells >= 4, "too few divisions to test"
    assert a.tissue.n_nodes > 4 + 2 * a.tissue.n_cells, "no yielding"  # nodes beyond divisions'
    _same_tissue(a.tissue, b.tissue)
    keys = ("step", "cells", "nodes", "divisions", "energy", "sweeps", "proposals", "accept_rate",
            "hit_cap")
    assert [[r[k] for k in keys] for r in ra] == [[r[k] for k in keys] for r in rb]


def _member_scenes():
    """Member 0 (GROW: divisions and yielding) and three more on larger grids that do not grow:
    they need larger capacities (checked below), so each batch holding one pads member 0
    further, at the cost of no extra capacity levels."""
    still = {"growth.cell_expansion_rate": 0.0}
    grid = [{**GROW, "tissue": {"start": "grid", "nx": nx, "ny": ny}} for nx, ny in ((4, 4),
                                                                                  (6, 5))]
    return [jl.load_scene(GROW),
            jl.load_scene(grid[0], **{"run.seed": 2, **still}),
            jl.load_scene(grid[1], **{"run.seed": 3, **still}),
            jl.load_scene(grid[0], **{"run.seed": 4, **still})]


@pytest.mark.slow  # vmap 176 s, both modes 379 s on the loaded 2-core machine (load ~8)
@pytest.mark.parametrize("mode", ["vmap", "map"])
def test_batch_member_is_the_same_alone_and_in_batches_of_2_and_4(mode):
    """Member 0 of batches of 1, 2 and 4 (the others larger: a larger common capacity) ends with
    the same tissue and records as run alone by :class:`Simulation` at its own capacity."""
    scenes = _member_scenes()
    ref = scenes[0].simulation()
    ref_recs = ref.run(scenes[0].steps)
    # ("nodes" left out against Simulation: in a step that yields, Simulation's record counts
    # the nodes before the yield and the batch's after it; a bookkeeping difference, not a draw)
    keys = ("step", "cells", "divisions", "sweeps", "proposals", "accept_rate", "hit_cap")
    caps, recs = [], []
    for width in (1, 2, 4):
        b = BatchSimulation([s.simulation() for s in scenes[:width]], mode=mode)
        b.run(scenes[0].steps)
        assert [st.label for st in b.status] == ["ok"] * width
        caps.append(b.capacity)
        recs.append(b.records[0])
        _same_tissue(b.sims[0].tissue, ref.tissue)
        assert ([[r[k] for k in keys] for r in b.records[0]]
                == [[r[k] for k in keys] for r in ref_recs])
    assert recs[0] == recs[1] == recs[2]
    assert caps[0] != caps[1] and caps[0] != caps[2], caps  # the padding did differ


@pytest.mark.slow  # 183 s on the loaded 2-core machine (load ~8)
def test_batch_member_division_survives_another_members_capacity_growth():
    """Member 0 of GROW beside a second GROW member (seed 4) whose yield at step 12 grows the
    batch's capacity in the call where member 0 divides: member 0 should still equal its run
    alone (it ends at the capacity it reaches alone)."""
    scenes = [jl.load_scene(GROW), jl.load_scene(GROW, **{"run.seed": 4})]
    ref = scenes[0].simulation()
    ref.run(scenes[0].steps)
    b = BatchSimulation([s.simulation() for s in scenes], mode="vmap")
    b.run(scenes[0].steps)
    assert b.capacity == ref.capacity
    _same_tissue(b.sims[0].tissue, ref.tissue)


SCREEN_SCENE = """
[tissue]
start = "grid"
nx = 5
ny = 5
[effects]
enabled = ["area", "wall_springs", "growth", "division", "yielding"]
[mechanics]
lambda_length = 100.0
T = 5.0
energy_threshold = 1.0
max_sweeps = 40
[growth]
cell_expansion_rate = 20.0
[run]
steps = 4
max_cells = 60
[output]
pictures = false
"""

# Four members on a 5x5 grid; only the last, with a division threshold below its cells' areas,
# divides (25 -> 50 cells), which grows the capacity that the other three are padded to in
# batches of 2 (the third) and 4. Growth, T = 5 and a small energy_threshold make them move (at
# rest a grid rejects every move). None of the three divides, so the batch bug of the xfail test
# above cannot act. This screen also gives equal rows on e8126df (checked): there the draws
# depended on the colour tables' S only (the old flat draws were prefix-stable in G), and the
# division grows G here, not S; a screen whose S grows (benchmarks/screen_batching.py, 64 cells,
# minutes per batch size) is too slow for a test. The capacity-sensitive comparisons that fail
# on e8126df are the relaxation and growth tests above.
SCREEN = """
[screen]
scene = "scene.toml"
seeds = [1]
[parameters]
"growth.rel_cell_div_threshold" = [10.0, 11.0, 12.0, 0.5]
[metrics]
builtin = ["cells", "tissue_area", "convexity", "isoperimetric_ratio", "mean_aspect_ratio"]
"""


@pytest.mark.slow  # 197 s on the loaded 2-core machine (load ~8)
def test_screen_rows_do_not_depend_on_batch_size(tmp_path):
    """The same screen with ``batch_size`` 1, 2 and 4 gives the same rows (all but wall_s)."""
    from jaxleaf.screening.run import screen
    from jaxleaf.screening.spec import load_screen

    (tmp_path / "scene.toml").write_text(SCREEN_SCENE)
    (tmp_path / "screen.toml").write_text(SCREEN)
    rows = {}
    for bs in (1, 2, 4):
        spec = load_screen(tmp_path / "screen.toml", batch_size=bs)
        res = screen(spec, out=None, progress=False, plot=False)
        rows[bs] = [{k: v for k, v in r.items() if k != "wall_s"} for r in res.rows]
        assert [r["status"] for r in rows[bs]] == ["ok"] * 4
    assert rows[1][3]["cells"] > 25 and all(r["cells"] == 25 for r in rows[1][:3])  # premise
    assert rows[1] == rows[2] == rows[4]
