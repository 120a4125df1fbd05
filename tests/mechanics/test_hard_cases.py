"""Hard cases that must stay stable: each ends with a finite, valid tissue (``validate()`` green,
no NaN/Inf, positive areas, simple polygons) or a clear, named error, never garbage.

Stiff chemistry, tiny / elongated / many-noded cells, high temperature and huge steps, repeated
divisions of one lineage and next to the margin, near-zero concentrations and huge production,
float32 runs of the Fig. 2 and Fig. 5 scenes, a seeded fuzz of random moves, divisions and
insertions; long growth to 2000+ cells and the bigger fuzz in the slow tier.
"""


import jax
import numpy as np
import pytest
from helpers import REPO

import jaxleaf as jl
from jaxleaf import MechParams, pack, relax, unpack_into
from jaxleaf.chemistry.solver import Chemistry, ChemistryError
from jaxleaf.io.stats import aspect_ratios
from jaxleaf.mechanics.growth import ConstantGrowth
from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation, TopologyOptions
from jaxleaf.mechanics.topology import divide_cell, split_element, yield_walls
from jaxleaf.models import AuxinGrowth, Morphogen, Venation

CONFIGS = REPO / "configs"
L_T = 3.09017
HAM = jl.Hamiltonian.from_names(("area", "wall_springs"))


def assert_valid(t, chem_tol=None):
    """The tissue is valid and finite; chemicals (if ``chem_tol``) are >= -chem_tol."""
    t.touch()
    t.validate()  # rings, orientation, positive areas, simple polygons and outline, walls
    assert np.all(np.isfinite(t.pos))
    assert np.all(t.areas() > 0)
    assert np.all(np.isfinite(t.chem))
    for v in t.cell.values():
        if v.dtype.kind == "f":
            assert np.all(np.isfinite(v))
    for v in t.wall_state.values():
        assert np.all(np.isfinite(v))
    if chem_tol is not None:
        assert t.chem.size == 0 or t.chem.min() >= -chem_tol, t.chem.min()
        for v in t.wall_state.values():
            assert v.min(initial=0.0) >= -chem_tol


def relax_into(t, params, sweeps=20, criterion="fixed", seed=0, ham=HAM, cap=None):
    s = pack(t, cap)
    s, st = relax(s, ham, params, jax.random.PRNGKey(seed), sweeps, criterion)
    unpack_into(s.data, t)
    return st, s.capacity


# ----------------------------------------------------------------------------- stiff chemistry


def _stiff_tissue():
    """3x3 grid: walls 10 long, cells 100 in area; D = 2e4 gives diffusion rates ~1e4 per unit
    time against a decay of 1e-3: rates spanning 1e-3 .. 1e4."""
    t = jl.grid(3, 3, size=10.0)
    m = Morphogen(D=(2e4,), aux_breakdown=1e-3, leaf_tip_source=1.0)
    return t, m


def test_stiff_chemistry_tsit5_step_limit_is_reported():
    t, m = _stiff_tissue()
    chem = Chemistry(m, rd_dt=10.0, solver="tsit5", max_steps=256)
    chem.initial_conditions(t)
    with pytest.raises(ChemistryError) as ei:
        chem.solve(pack(t), step=4, tissue=t)
    msg = str(ei.value)
    assert "step 4" in msg and "'morphogen'" in msg and "kvaerno5" in msg
    assert "\n" not in msg


def test_stiff_chemistry_kvaerno5_completes():
    t, m = _stiff_tissue()
    chem = Chemistry(m, rd_dt=10.0, solver="kvaerno5", rtol=1e-6, atol=1e-9, max_steps=256)
    chem.initial_conditions(t)
    s, info = chem.solve(pack(t), step=0, tissue=t)
    unpack_into(s.data, t)
    assert_valid(t, chem_tol=1e-8)
    c = t.chem[:, 0]
    # Fast diffusion: the tissue is well mixed, and the total is what the source put in.
    assert c.max() - c.min() < 1e-2 * c.mean()
    total = np.sum(c * t.areas())
    src = t.areas()[t.cell["source"] > 0].sum()
    assert total == pytest.approx(src * 10.0 * np.exp(-1e-3 * 5.0), rel=1e-3)
    assert info["ode_steps"] < 256


# ----------------------------------------------------------------------------- odd geometry


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_very_small_cells():
    """A hex tissue scaled by 1e-3 (rest length, step size, growth and thresholds scaled with it)
    grows and divides like the unscaled one: valid throughout."""
    s = 1e-3
    t = jl.hex_tissue(3, 3, radius=10.0)
    t.pos = t.pos * s
    t.cell["target_area"] = t.areas()
    t.base_area = float(np.mean(t.areas()))
    params = MechParams(edge_rest_length=10.0 * s, mc_stepsize=0.4 * s, lambda_length=100.0 * s * s,
                        T=1e-12, energy_threshold=1e-12)
    sim = Simulation(t, params=params, mechanics=MechanicsOptions(criterion="fixed",
                                                                 max_sweeps=10),
                     housekeeping=ConstantGrowth(cell_expansion_rate=20.0 * s * s,
                                                 rel_cell_div_threshold=1.5),
                     topology=TopologyOptions(yielding_threshold=2.0), seed=0)
    for _ in range(25):
        sim.step()
    assert_valid(t)
    assert t.n_cells > 9
    assert np.abs(t.pos).max() < 1.0


def test_tiny_cells_with_unscaled_step_size_reject_rather_than_invert():
    t = jl.hex_tissue(3, 3, radius=10.0)
    t.pos = t.pos * 1e-3
    t.cell["target_area"] = t.areas()
    before = t.pos.copy()
    st, _ = relax_into(t, MechParams(edge_rest_length=0.01, mc_stepsize=0.4, T=1.0), sweeps=20)
    assert_valid(t)
    assert int(st.accepted) < int(st.proposals)
    assert np.abs(t.pos - before).max() < 0.3  # no node jumped across the tissue


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_very_elongated_cells():
    """Cells of aspect ratio ~40 relax and divide over their short axis; with the cell-length
    term on too (it needs the moments)."""
    t = jl.rectangle(width=200.0, height=5.0, nx=60, ny=2)
    assert aspect_ratios(t)[0] > 20
    ham = jl.Hamiltonian.from_names(("area", "wall_springs", "cell_length"))
    t.cell["target_length"] = np.full(1, 200.0)
    t.cell["lambda_length"] = np.full(1, 1.0)
    relax_into(t, MechParams(), sweeps=30, ham=ham)
    assert_valid(t)
    assert aspect_ratios(t)[0] > 20
    r = divide_cell(t, 0, L_T)
    assert r is not None
    assert_valid(t)
    ar = aspect_ratios(t)
    assert np.all(ar > 8) and np.all(ar < 30)  # cut across: two halves, each half as long
    xs = [t.pos[ring][:, 0].mean() for ring in t.cells]
    assert xs[0] * xs[1] < 0  # one daughter on each side of the middle
    sim = Simulation(t, mechanics=MechanicsOptions(terms=("area", "wall_springs",
                                                          "cell_length"), max_sweeps=50),
                     housekeeping=ConstantGrowth(cell_expansion_rate=50.0,
                                                 rel_cell_div_threshold=0.4), seed=2)
    sim.run(4)
    assert_valid(t)
    assert t.n_cells > 2


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_cell_with_hundreds_of_nodes():
    t = jl.one_cell(n=300, radius=100.0)  # elements 2.09 long, area 31400
    st, _ = relax_into(t, MechParams(), sweeps=30, criterion="virtualleaf")
    assert_valid(t)
    r = divide_cell(t, 0, L_T)
    assert r is not None and t.n_cells == 2
    assert_valid(t)
    assert all(len(ring) > 150 for ring in t.cells)
    relax_into(t, MechParams(), sweeps=10)
    assert_valid(t)


def test_yielded_big_cell():
    """A 10-gon of radius 100 (elements 62 long) yields repeatedly into a cell of hundreds of
    nodes, which relaxes and divides validly."""
    t = jl.one_cell(n=10, radius=100.0)
    for _ in range(10):
        if not yield_walls(t, 1.0 * L_T):
            break
        assert_valid(t)
    assert t.n_nodes >= 200
    relax_into(t, MechParams(), sweeps=20)
    assert_valid(t)
    assert divide_cell(t, 0, L_T) is not None
    assert_valid(t)


def test_high_temperature_and_huge_steps_reject_instead_of_inverting():
    t = jl.hex_tissue(4, 4, radius=10.0)
    for T, step in ((1e6, 50.0), (1e6, 0.4), (1.0, 1e3)):
        st, _ = relax_into(t, MechParams(T=T, mc_stepsize=step), sweeps=40, seed=int(step))
        assert_valid(t)
        if step > 10:
            assert int(st.accepted) < 0.5 * int(st.proposals)  # most huge moves are refused


# ----------------------------------------------------------------------------- divisions


def test_many_divisions_of_one_lineage():
    """Cell 0 (always the daughter on the ring-start side) divides again and again, with a short
    relaxation between divisions: slivers either divide validly or are refused unchanged."""
    t = jl.one_cell(n=40, radius=30.0)
    p = MechParams(T=0.1)
    cap = pack(t).capacity  # room for the whole lineage: one compiled relaxation
    cap = cap._replace(**{f: 4 * getattr(cap, f) for f in ("N", "E", "C", "W", "P", "B")})
    divided = refused = 0
    for i in range(14):
        before = (t.pos.copy(), [list(r) for r in t.cells])
        r = divide_cell(t, 0, L_T)
        if r is None:
            refused += 1
            assert np.array_equal(t.pos, before[0]) and t.cells == before[1]
        else:
            divided += 1
            assert r.parent == 0
        assert_valid(t)
        _, cap = relax_into(t, p, sweeps=5, seed=i, cap=cap)
        assert_valid(t)
    assert divided >= 8


def test_divisions_next_to_the_margin():
    """Only margin cells divide, repeatedly (the cut's ends split outline elements)."""
    t = jl.hex_tissue(4, 4, radius=10.0)
    rng = np.random.default_rng(0)
    cap = None
    for i in range(30):
        topo = t.topology
        margin = np.unique(topo.he_cell[topo.he_twin < 0])
        c = int(rng.choice(margin))
        n_out = len(topo.outline)
        r = divide_cell(t, c, L_T)
        assert_valid(t)
        if r is not None:
            assert len(t.topology.outline) >= n_out
        if i % 10 == 9:
            _, cap = relax_into(t, MechParams(), sweeps=5, seed=i, cap=cap)
            assert_valid(t)
    assert t.n_cells > 30


# ----------------------------------------------------------------------------- chemistry extremes


def test_near_zero_concentrations_stay_non_negative():
    t = jl.hex_tissue(4, 4, radius=10.0)
    chem = Chemistry(Venation(D=(1e-3, 0.0)), rd_dt=50.0, rtol=1e-6, atol=1e-12)
    chem.initial_conditions(t)
    t.chem[:] = 1e-300  # denormal-adjacent
    t.chem[3, 0] = 1e-12
    s, _ = chem.solve(pack(t), step=0, tissue=t)
    unpack_into(s.data, t)
    assert_valid(t, chem_tol=1e-12)


def test_huge_production_rates_stay_finite_and_non_negative():
    t = jl.hex_tissue(4, 4, radius=10.0)
    chem = Chemistry(Morphogen(leaf_tip_source=1e8, aux_breakdown=1e-3, D=(1.0,)), rd_dt=10.0)
    chem.initial_conditions(t)
    s, _ = chem.solve(pack(t), step=0, tissue=t)
    unpack_into(s.data, t)
    assert_valid(t, chem_tol=1e-6)
    assert t.chem.max() > 1e8
    t2 = jl.hex_tissue(3, 3, radius=10.0)
    chem2 = Chemistry(AuxinGrowth(leaf_tip_source=1e6, transport_rate=100.0), rd_dt=10.0)
    chem2.initial_conditions(t2)
    s2, _ = chem2.solve(pack(t2), step=0, tissue=t2)
    unpack_into(s2.data, t2)
    assert_valid(t2, chem_tol=1e-6)
    assert t2.chem[:, 0].max() > 1e3


# ----------------------------------------------------------------------------- float32 scenes


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_float32_fig2a_scene_stays_valid():
    scene = jl.load_scene(CONFIGS / "fig2a_stiff_margin.toml",
                          run={"dtype": "float32", "max_cells": 24, "steps": 400})
    res = jl.run(scene, progress=False)
    assert res.tissue.n_cells >= 24
    assert_valid(res.tissue)


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_float32_chemistry_and_energy_match_float64():
    """float32 against float64 on the same tissue: the Fig. 5 model's solve on VirtualLeaf's
    4-cell leaf (virtualleaf convention, t = 200; auxin, cytosolic and membrane PIN) agrees to
    1e-5 of each chemical's largest value (measured 1-3e-7, also for Tutorial 5 on a hex patch in
    the physical convention), with the same number of solver steps within 10 %; the energy of
    the same positions agrees to 1e-6."""
    from jaxleaf.chemistry.solver import integrate

    t = jl.read_leafml(CONFIGS / "leaves" / "auxin_growth.xml.gz")
    m = AuxinGrowth(leaf_tip_source=0.01, D=(0.001, 0.0))
    m.initial_conditions(t)
    cases = [(m, t, 200.0, "virtualleaf")]
    for model, tis, t1, conv in cases:
        out = {}
        for dt in (np.float64, np.float32):
            sol = integrate(model, pack(tis, dtype=dt), t1, convention=conv)
            assert bool(sol.ok) and sol.chem.dtype == dt
            out[dt] = (np.asarray(sol.chem[: tis.n_cells], float),
                       np.asarray(sol.wall_chem, float), int(sol.num_steps))
        (c64, w64, n64), (c32, w32, n32) = out[np.float64], out[np.float32]
        assert np.all(np.ptp(c64, axis=0) > 0)  # something happened
        np.testing.assert_array_less(np.abs(c32 - c64).max(axis=0), 1e-5 * np.abs(c64).max(0))
        assert np.abs(w32 - w64).max() < 1e-5 * np.abs(w64).max()
        assert abs(n32 - n64) <= 0.1 * n64 + 1
    r = jl.random_tissue(5, 40)
    e = [float(HAM.energy(pack(r, dtype=dt), MechParams())) for dt in (np.float64, np.float32)]
    assert e[1] == pytest.approx(e[0], rel=1e-6)


@pytest.mark.slow
def test_float32_growth_statistics_match_float64():
    """Fig. 2A grown 400 steps with seeds 1-3 in float32 and in float64: the mean of each tissue
    statistic over the seeds differs by less than three standard errors of the difference
    (the seed-to-seed spread), plus 1 % of the value for statistics that hardly vary."""
    keys = ("tissue_area", "convexity", "isoperimetric_ratio", "mean_aspect_ratio",
            "mean_cell_area", "mean_neighbours")
    vals = {}
    for dt in ("float64", "float32"):
        rows = []
        for seed in (1, 2, 3):
            sc = jl.load_scene(CONFIGS / "fig2a_stiff_margin.toml",
                               run={"dtype": dt, "steps": 400, "max_cells": 10_000,
                                    "seed": seed})
            st = jl.stats(jl.run(sc, progress=False).tissue)
            assert st["step"] == 400
            rows.append([float(st[k]) for k in keys])
        vals[dt] = np.array(rows)
    a, b = vals["float64"], vals["float32"]
    se = np.sqrt(a.var(axis=0, ddof=1) / 3 + b.var(axis=0, ddof=1) / 3)
    diff = np.abs(a.mean(axis=0) - b.mean(axis=0))
    ok = diff < 3 * se + 0.01 * np.abs(a.mean(axis=0))
    assert np.all(ok), dict(zip(keys, diff / (se + 1e-300)))


def _fig5_scene(**run):
    if (CONFIGS / "fig5_auxin_growth.toml").is_file():
        return jl.load_scene(CONFIGS / "fig5_auxin_growth.toml", run=dict(dtype="float32", **run))
    return jl.load_scene({  # the same scene from a dict (the config file is another developer's)
        "tissue": {"start": "hex", "nx": 2, "ny": 2, "radius": 10.0},
        "effects": {"enabled": ["area", "wall_springs", "growth", "division", "yielding",
                                "chemistry"]},
        "growth": {"rule": "model"},
        "chemistry": {"model": "auxin_growth", "rd_dt": 10.0},
        "model": {"leaf_tip_source": 0.01, "transport": 0.36, "D": [0.001, 0.0],
                  "aux_breakdown": 1e-4, "cell_expansion_rate": 50.0},
        "run": dict({"seed": 1, "dtype": "float32"}, **run),
    })


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_float32_fig5_scene_stays_valid():
    res = jl.run(_fig5_scene(max_cells=8, steps=80), progress=False)
    assert res.tissue.n_cells >= 8
    assert_valid(res.tissue, chem_tol=1e-5)
    assert res.tissue.chem[:, 0].max() > 0


@pytest.mark.slow
def test_float32_fig5_scene_long_stays_valid():
    res = jl.run(_fig5_scene(max_cells=60, steps=300), progress=False)
    assert res.tissue.n_cells >= 60
    assert_valid(res.tissue, chem_tol=1e-5)


# ----------------------------------------------------------------------------- fuzz


def _fuzz(seed, n_ops):
    """Random moves (relaxations at random T and step size), divisions of random cells, element
    splits at random points and yielding at random thresholds, each checked by validate()."""
    rng = np.random.default_rng(seed)
    t = jl.random_tissue(seed, n=int(rng.integers(4, 30)), radius=float(rng.uniform(10, 60)))
    assert_valid(t)
    cap = None
    counts = dict(move=0, divide=0, refused=0, split=0, yield_=0)
    for i in range(n_ops):
        op = rng.choice(["move", "divide", "split", "yield"], p=[0.2, 0.4, 0.25, 0.15])
        if op in ("split", "yield") and max(len(r) for r in t.cells) > 60:
            op = "divide"  # keep rings (and the crossing-test tables) small
        if op == "move":
            p = MechParams(T=float(10 ** rng.uniform(-2, 4)),
                           mc_stepsize=float(10 ** rng.uniform(-1, 1)),
                           lambda_length=float(rng.choice([1.0, 100.0])))
            _, cap = relax_into(t, p, sweeps=3, seed=i, cap=cap)
            counts["move"] += 1
        elif op == "divide":
            c = int(rng.integers(t.n_cells))
            r = divide_cell(t, c, L_T * float(rng.uniform(0.1, 2.0)),
                            float(rng.uniform(0.0, 0.3)))
            counts["divide" if r is not None else "refused"] += 1
        elif op == "split":
            c = int(rng.integers(t.n_cells))
            ring = t.cells[c]
            k = int(rng.integers(len(ring)))
            a, b = ring[k], ring[(k + 1) % len(ring)]
            f = float(rng.uniform(0.05, 0.95))
            split_element(t, c, a, b, t.pos[a] + f * (t.pos[b] - t.pos[a]))
            counts["split"] += 1
        else:  # the longest 0-10 % of the elements (bounded growth)
            lens = np.hypot(*(t.pos[t.topology.he_next] - t.pos[t.topology.he_node]).T)
            yield_walls(t, float(np.quantile(lens, rng.uniform(0.9, 1.0))))
            counts["yield_"] += 1
        assert_valid(t)
    return counts


@pytest.mark.parametrize("seed", [0, *(pytest.param(k, marks=pytest.mark.slow) for k in (1, 2, 3))])
def test_fuzz_random_moves_divisions_insertions(seed):
    counts = _fuzz(seed, 40)
    assert counts["divide"] > 0 and counts["split"] > 0 and counts["move"] > 0


#: A 21-node non-convex cell (from a fuzz run) whose cut crosses an element at 0.20 of its length
#: from a node: with collapse_node_threshold 0.204 the cut reuses that node, off the cut line, and
#: the straight new wall to it crossed the cell's own outline (daughter not simple) until
#: divide_cell checked the wall and fell back to the exact cut points.
DIV_POLY = [
    [9.360908, 21.31217], [9.213306, 21.343388], [7.613478, 23.385002], [6.145608, 25.548607],
    [4.415972, 23.690192], [2.389711, 21.534019], [-0.496832, 20.522561],
    [-3.381439, 19.672405], [-5.014637, 17.784744], [-5.337479, 14.617276],
    [-5.508364, 11.770925], [-6.750839, 9.02203], [-8.119177, 6.201148], [-5.555607, 7.111303],
    [-2.937273, 7.791512], [-0.157001, 8.775131], [2.422673, 9.864794], [2.761881, 14.063052],
    [-0.500613, 15.858114], [3.881548, 17.43759], [7.551527, 20.395055]]


def test_division_reusing_an_off_line_node_keeps_daughters_simple():
    """The cut of DIV_POLY would reuse a node off the cut line (collapse threshold 0.204) and
    leave a non-simple daughter: divide_cell falls back to the exact crossing points, so the
    cell *is* divided, exactly as with threshold 0, both daughters simple, area conserved."""
    def fresh():
        return jl.Tissue(pos=np.array(DIV_POLY), cells=[list(range(len(DIV_POLY)))])

    t = fresh()
    assert_valid(t)
    a0 = t.areas().sum()
    r = divide_cell(t, 0, 2.7558423228727444, 0.2041025349138392)
    assert r is not None and t.n_cells == 2
    assert_valid(t)
    assert t.areas().sum() == pytest.approx(a0, rel=1e-12)
    exact = fresh()
    assert divide_cell(exact, 0, 2.7558423228727444, 0.0) is not None
    np.testing.assert_array_equal(t.pos, exact.pos)
    assert t.cells == exact.cells
    # the cut's two end nodes are new nodes on the cut line (no node was reused)
    from jaxleaf.mechanics.topology import division_plan
    _, cen, axis = division_plan(np.array(DIV_POLY))
    assert len(r.new_nodes) >= 2
    for v in r.new_nodes[:2]:
        assert abs((t.pos[v] - cen) @ axis) < 1e-9


#: A C-shaped cell, open to the right: its cut (through the centroid x = 28.1, perpendicular to
#: the long x axis) crosses both arms, four elements
C_POLY = [(0, 0), (60, 0), (60, 10), (10, 10), (10, 20), (60, 20), (60, 30), (0, 30)]


def test_refused_division_changes_nothing():
    """A division that cannot be made (the C cell's cut crosses four elements) is refused and
    leaves every array of the tissue as it was (VirtualLeaf would still halve the target
    area); the same call on the C's convex hull does divide, so the check can fail."""
    from jaxleaf.mechanics.topology import division_plan

    def tissue(poly):
        t = jl.Tissue(pos=np.array(poly, float), cells=[list(range(len(poly)))])
        t.cell["target_area"] = np.array([900.0])
        t.cell["target_length"] = np.array([60.0])
        t.cell["lambda_length"] = np.array([2.0])
        assert_valid(t)
        return t

    t = tissue(C_POLY)
    assert len(division_plan(t.pos[t.cells[0]])[0]) == 4
    before = t.copy()
    assert divide_cell(t, 0, L_T) is None
    np.testing.assert_array_equal(t.pos, before.pos)
    assert t.cells == before.cells
    for k, v in before.cell.items():
        np.testing.assert_array_equal(t.cell[k], v, err_msg=k)
    assert t.n_nodes == before.n_nodes and t.base_area == before.base_area
    u = tissue([(0, 0), (60, 0), (60, 30), (0, 30)])  # the C's convex hull
    r = divide_cell(u, 0, L_T)
    assert r is not None and u.n_cells == 2
    assert u.cell["target_area"].tolist() == [450.0, 450.0]
    assert_valid(u)


@pytest.mark.parametrize("threshold,reused", [(0.05, True), (0.04, False)])
def test_collapse_threshold_off_a_node(threshold, reused):
    """The cut of a 20 x 10 rectangle (x = 10) crosses its bottom element (9.5, 0) -> (20, 0) at
    0.5 / 10.5 = 0.048 of its length from the node at 9.5, and the top one half way: with
    collapse_node_threshold 0.05 the cut reuses that node (the wall ends at (9.5, 0)), with
    0.04 it splits the element at (10, 0); the top element is split either way."""
    pos = np.array([(0, 0), (9.5, 0), (20, 0), (20, 10), (0, 10)], float)
    t = jl.Tissue(pos=pos, cells=[[0, 1, 2, 3, 4]])
    r = divide_cell(t, 0, L_T, threshold)
    assert r is not None
    assert_valid(t)
    shared = set(t.cells[0]) & set(t.cells[1])
    bottom = [v for v in shared if abs(t.pos[v, 1]) < 1e-12]
    top = [v for v in shared if abs(t.pos[v, 1] - 10) < 1e-12]
    assert len(bottom) == 1 and len(top) == 1
    np.testing.assert_allclose(t.pos[top[0]], (10.0, 10.0))
    if reused:
        assert bottom[0] == 1 and bottom[0] not in r.new_nodes
    else:
        assert bottom[0] >= 5 and bottom[0] in r.new_nodes
        np.testing.assert_allclose(t.pos[bottom[0]], (10.0, 0.0))


def test_yielding_skips_elements_touching_fixed_nodes():
    """VirtualLeaf (Mesh::DisplaceNodes queues for InsertNodes only elements whose two nodes
    are free): a long element touching a fixed node never yields, the others do, round after
    round; with no fixed node every element yields."""
    t = jl.one_cell(n=10, radius=100.0)  # elements 62 long
    t.node_fixed[[0, 5]] = True
    fixed_elements = {(9, 0), (0, 1), (4, 5), (5, 6)}
    ring0 = list(t.cells[0])
    assert all((ring0[i], ring0[(i + 1) % 10]) in fixed_elements or
               not ({ring0[i], ring0[(i + 1) % 10]} & {0, 5}) for i in range(10))
    new = yield_walls(t, 4 * L_T)
    assert len(new) == 6  # 10 elements, 4 touch a fixed node
    for _ in range(3):
        yield_walls(t, 4 * L_T)
    assert_valid(t)
    ring = t.cells[0]
    k = len(ring)
    for i in range(k):
        a, b = ring[i], ring[(i + 1) % k]
        if (a, b) in fixed_elements:  # still the original, unsplit element
            assert np.hypot(*(t.pos[b] - t.pos[a])) > 60
        else:
            assert not ({a, b} & {0, 5})
    assert k == 4 + 6 * 8  # each free element split three times over (8 pieces)
    free = jl.one_cell(n=10, radius=100.0)
    assert len(yield_walls(free, 4 * L_T)) == 10


@pytest.mark.slow
def test_growth_never_yields_elements_at_fixed_nodes():
    """End to end (the device loop's yield test and the host's yield_walls): a growing cell
    whose elements all pass the yield threshold gets nodes in every element but the four that
    touch its two fixed nodes, and the run goes on (no endless yield exit)."""
    t = jl.one_cell(n=10, radius=20.0)  # elements 12.4 long
    t.node_fixed[[0, 5]] = True
    sim = Simulation(t, mechanics=MechanicsOptions(criterion="fixed", max_sweeps=5),
                     topology=TopologyOptions(yielding_threshold=2.0, division=False),
                     housekeeping=ConstantGrowth(cell_expansion_rate=30.0), seed=0)
    sim.run(10)
    assert t.step == 10
    assert_valid(t)
    ring = t.cells[0]
    k = len(ring)
    for v in (0, 5):
        i = ring.index(v)
        assert {ring[i - 1], ring[(i + 1) % k]} <= set(range(10)), v  # original neighbours
    assert k > 10 + 6  # the free elements did yield


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4, 24))
def test_fuzz_random_moves_divisions_insertions_long(seed):
    _fuzz(seed, 150)


# ----------------------------------------------------------------------------- long growth


@pytest.mark.slow
def test_long_growth_to_2000_cells_stays_valid():
    t = jl.one_cell()
    sim = Simulation(t, seed=5)
    steps = 0
    while t.n_cells < 2000:
        rec = sim.step()
        steps += 1
        assert np.isfinite(rec["energy"])
        if steps % 100 == 0:
            assert_valid(t)
        assert steps < 6000
    assert_valid(t)
    a = t.areas()
    assert a.min() > 0.05 * a.mean()  # no collapsed cells
