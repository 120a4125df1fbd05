"""Topology updates: division over the short axis, yielding, wall remapping, refused divisions,
random-division fuzzing, growth with validate() after every step, no recompilation in capacity."""

import jax
import numpy as np
import pytest

import jaxleaf as jl
from jaxleaf.mechanics.metropolis import relax
from jaxleaf.mechanics.simulate import Simulation
from jaxleaf.mechanics.topology import divide_cell, remap_wall_state, yield_walls
from jaxleaf.tissue.packing import pack

L_T = 3.09017


def test_rectangle_divides_into_two_unit_squares():
    t = jl.rectangle(2.0, 1.0)
    r = divide_cell(t, 0, L_T)
    assert r is not None and t.n_cells == 2
    t.validate()
    np.testing.assert_allclose(t.areas(), [1.0, 1.0])
    # The new wall is perpendicular to the long (x) axis: it runs along x = 0.
    wall = [v for v in set(t.cells[0]) & set(t.cells[1])]
    assert len(wall) == 2
    np.testing.assert_allclose(t.pos[wall, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(sorted(t.pos[wall, 1]), [-0.5, 0.5])
    np.testing.assert_allclose(t.cell["target_area"], t.areas().sum() / 2 * np.ones(2) * 0 + 1.0)


def test_new_wall_gets_interior_nodes_and_neighbours_get_cut_nodes():
    t = jl.grid(3, 1, size=20.0)
    t.cell["target_length"][:] = [10, 20, 30]
    t.cell["lambda_length"][:] = [1, 2, 3]
    t.cell["cell_type"][:] = [4, 5, 6]
    t.cell["custom"] = np.array([7.0, 8.0, 9.0])
    n0 = t.n_nodes
    # Make the middle cell long in y so the cut runs along x and splits its neighbours' walls.
    t.pos[:, 1] *= 2.0
    t.cell["target_area"] = t.areas()
    r = divide_cell(t, 1, L_T)
    t.validate()
    d = r.daughter
    # Cut length 20 -> floor(20 / L_T / 4 + 0.5) = 2 interior nodes; two cut nodes split walls.
    assert t.n_nodes == n0 + 2 + 2
    for c in (0, 2):
        assert len(t.cells[c]) == 5  # the neighbours got the new cut node
    for f, v in (("target_length", 20), ("lambda_length", 2), ("cell_type", 5), ("custom", 8.0)):
        assert t.cell[f][1] == v and t.cell[f][d] == v
    assert t.cell["target_area"][1] == pytest.approx(t.cell["target_area"][d])


def test_cut_near_a_node_reuses_it():
    t = jl.rectangle(2.0, 1.0, nx=2, ny=1)  # node at the bottom/top midpoints
    n0 = t.n_nodes
    divide_cell(t, 0, L_T)
    assert t.n_nodes == n0  # both cut points fall on existing nodes
    t.validate()


def test_refused_division_changes_nothing():
    # A tall Pi-shaped cell: the horizontal cut through the centroid crosses both legs.
    pts = [(0, 0), (1, 0), (1, 9), (4, 9), (4, 0), (5, 0), (5, 10), (0, 10)]
    t = jl.Tissue(pos=np.array(pts, float), cells=[list(range(8))])
    t.validate()
    before = t.copy()
    assert divide_cell(t, 0, L_T) is None
    assert t.cells == before.cells and np.array_equal(t.pos, before.pos)
    assert np.array_equal(t.cell["target_area"], before.cell["target_area"])


def test_yielding_inserts_midpoint_in_both_cells_and_outline():
    t = jl.grid(2, 1, size=20.0)
    new = yield_walls(t, 4 * L_T)
    t.validate()
    assert len(new) == 7  # every element of length 20 > 12.36: 7 distinct elements
    shared = set(t.cells[0]) & set(t.cells[1])
    assert len(shared) == 3  # the shared wall got its midpoint in both rings
    assert len(t.topology.outline) == 12


def test_wall_state_shared_by_length_and_conserved():
    t = jl.grid(3, 1, size=20.0)
    t.pos[:, 1] *= 2.0
    t.wall_chem_names = ("PIN",)
    rng = np.random.default_rng(0)
    for k in t.topology.wall_keys:
        t.wall_state[k] = rng.uniform(1, 2, (2, 1))
    total = sum(v.sum() for v in t.wall_state.values())
    old_topo, old_pos, old_state = t.topology, t.pos.copy(), dict(t.wall_state)
    r = divide_cell(t, 1, L_T)
    parent_of = np.array([0, 1, 2, 1])
    remap_wall_state(t, old_topo, old_pos, old_state, {}, parent_of)
    t.validate()
    assert set(t.wall_state) == set(t.topology.wall_keys)
    assert sum(v.sum() for v in t.wall_state.values()) == pytest.approx(total)
    # The wall between the daughters starts empty.
    key = (1, r.daughter, 0)
    assert np.all(t.wall_state[key] == 0)
    # Walls (0,1) and (0,3) split the old wall (0,1) by length: side 0 of cell 0 is preserved.
    k01, k03 = (0, 1, 0), (0, 3, 0)
    np.testing.assert_allclose(t.wall_state[k01][0] + t.wall_state[k03][0],
                               old_state[(0, 1, 0)][0])


@pytest.mark.slow  # 16-30 s: moved out of the default tier to keep it under 10 minutes
def test_random_divisions_keep_tissue_valid():
    """Fuzz: 500 divisions of random cells (with occasional relaxation) stay valid."""
    rng = np.random.default_rng(42)
    t = jl.random_tissue(0, 16, radius=60.0)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = jl.MechParams(lambda_length=1.0, T=0.5, mc_stepsize=0.2)
    done, refused, i = 0, 0, 0
    cap = None  # one capacity for all relaxations: compile once
    while done < 500:
        c = int(rng.integers(t.n_cells))
        r = divide_cell(t, c, L_T / 8)
        if r is None:
            refused += 1
        else:
            done += 1
            t.validate()
        i += 1
        if i % 100 == 0:
            if cap is None:
                cap = pack(t).capacity
                cap = cap._replace(**{f: 8 * getattr(cap, f) for f in ("N", "E", "C", "W", "S",
                                                                         "Sc", "P", "B")})
            s = pack(t, cap)
            cap = s.capacity
            s, _ = relax(s, ham, p, jax.random.PRNGKey(i), 3, "fixed")
            jl.unpack_into(s.data, t)
            t.validate()
        assert i < 2000
    assert t.n_cells == 516
    assert refused < done


def _count_compiles():
    """A list that grows by one for every XLA compilation (or cache load) from now on."""
    seen = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    return seen


def test_growth_within_capacity_does_not_recompile():
    t = jl.one_cell()
    big = jl.Capacity(N=1024, E=2048, C=256, W=1024, G=64, S=64, Sc=256, P=2048, B=256, Sm=16)
    sim = Simulation(t, seed=0, capacity=big)
    sim.run(3)
    compiles = _count_compiles()
    recs = sim.run(400, max_cells=16)
    assert sum(r["divisions"] for r in recs) >= 10 and t.n_cells >= 16
    assert sum(r["nodes"] for r in recs) > 0 and t.n_nodes > 40  # yielding happened too
    assert sim.capacity == big  # stayed within the given capacity
    assert compiles == []  # divisions and yielding within capacity: no new program at all
    # Crossing the capacity does compile a new program (so the check above can fail).
    t2 = jl.one_cell()
    sim2 = Simulation(t2, seed=0, capacity=sim.capacity)
    sim2.tissue = jl.hex_tissue(20, 20)
    sim2._repack()
    sim2.step()
    assert len(compiles) >= 1


@pytest.mark.slow
def test_one_cell_grows_past_1000_cells_valid_throughout():
    t = jl.one_cell()
    sim = Simulation(t, seed=3)
    steps = 0
    while t.n_cells <= 1000:
        sim.step()
        steps += 1
        if steps % 5 == 0 or t.n_cells > 900:
            t.validate()
        assert steps < 2000
    t.validate()


def _two_walls_between_0_and_1():
    """grid(3, 1) stretched to 20 x 40 cells, sides in 4 elements; a wall break at the node a
    quarter up the wall between cells 0 and 1 makes two walls of that pair: A (the lower quarter)
    and B (the rest), with different transporters."""
    t = jl.grid(3, 1, size=20.0, sub=4)
    t.pos[:, 1] *= 2.0
    t.wall_chem_names = ("PIN",)
    x01 = t.pos[t.topology.wall_nodes[t.topology.wall_keys.index((0, 1, 0))]][:, 0].mean()
    on = np.nonzero(np.isclose(t.pos[:, 0], x01))[0]
    quarter = int(on[np.argsort(t.pos[on, 1])][1])
    t.wall_break[quarter] = True
    t.touch()
    t.validate()
    keys = [k for k in t.topology.wall_keys if k[:2] == (0, 1)]
    assert len(keys) == 2
    topo = t.topology
    ends = {k: set(topo.wall_nodes[topo.wall_keys.index(k)].tolist()) for k in keys}
    lower = min(keys, key=lambda k: t.pos[list(ends[k]), 1].min())
    upper = [k for k in keys if k != lower][0]
    for k in topo.wall_keys:
        t.wall_state[k] = np.ones((2, 1))
    t.wall_state[lower] = np.array([[1.0], [2.0]])
    t.wall_state[upper] = np.array([[30.0], [60.0]])
    return t, lower, upper, quarter


def test_walls_split_at_a_break_keep_their_own_amounts_through_division_and_yielding():
    t, lower, upper, quarter = _two_walls_between_0_and_1()
    total = sum(v.sum() for v in t.wall_state.values())
    # Cell 1 (20 x 40) divides across its long axis, at half height: wall B is cut, A is not.
    old_topo, old_pos, old_state = t.topology, t.pos.copy(), dict(t.wall_state)
    r = divide_cell(t, 1, L_T)
    assert r is not None
    remap_wall_state(t, old_topo, old_pos, old_state, {}, np.array([0, 1, 2, 1]))
    t.validate()
    assert t.wall_break[quarter] and not t.wall_break[r.new_nodes].any()
    assert sum(v.sum() for v in t.wall_state.values()) == pytest.approx(total)
    topo = t.topology
    between = {k: t.wall_state[k][:, 0].tolist() for k in topo.wall_keys
               if k[0] == 0 and k[1] in (1, r.daughter)}
    # A stays whole (one wall, its own amounts); B's quarter below the cut gets 1/3 of B, the
    # half above 2/3; pooling the pair would have mixed A into them.
    got = sorted(between.values())
    assert len(got) == 3
    np.testing.assert_allclose(got, [[1.0, 2.0], [10.0, 20.0], [20.0, 40.0]], rtol=1e-12)
    # Yielding splits elements of both walls; each stays one wall with its own amounts.
    old_topo, old_pos, old_state = t.topology, t.pos.copy(), dict(t.wall_state)
    new = yield_walls(t, 4.0)
    assert new and not t.wall_break[new].any()
    remap_wall_state(t, old_topo, old_pos, old_state, {}, np.arange(t.n_cells))
    t.validate()
    after = {k: t.wall_state[k][:, 0].tolist() for k in t.topology.wall_keys
             if k[0] == 0 and k[1] in (1, r.daughter)}
    assert sorted(map(tuple, after.values())) == sorted(map(tuple, between.values()))
    assert sum(v.sum() for v in t.wall_state.values()) == pytest.approx(total)


def test_break_on_a_junction_changes_nothing():
    t = jl.grid(3, 2, sub=2)
    keys = t.topology.wall_keys
    from jaxleaf.tissue.tissue import junction_nodes

    t.wall_break[junction_nodes(t.topology, t.n_nodes)] = True
    t.touch()
    assert t.topology.wall_keys == keys
