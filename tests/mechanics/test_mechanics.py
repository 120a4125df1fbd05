"""Energy terms and the checkerboard Metropolis kernel: exact local dH, T = 0 monotonicity,
analytic balance of a single cell, checkerboard against sequential sweeps, reproducibility."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_colour_dh_is_energy_difference

import jaxleaf as jl
from jaxleaf.mechanics.geometry import cell_areas, cell_sums, reference_points
from jaxleaf.mechanics.metropolis import colour_batch, relax
from jaxleaf.tissue.packing import pack

ALL = ("area", "wall_springs", "cell_length")


def _params(**kw):
    base = dict(lambda_length=100.0, T=1.0, mc_stepsize=0.4, rel_perimeter_stiffness=2.0)
    base.update(kw)
    return jl.MechParams(**base)


def _tissue_with_length():
    t = jl.random_tissue(11, 25)
    t.cell["lambda_length"] = np.full(t.n_cells, 3.0)
    t.cell["target_length"] = np.full(t.n_cells, 25.0)
    return t


@pytest.mark.parametrize("terms", [("area",), ("wall_springs",), ("cell_length",), ALL])
def test_colour_batch_dH_equals_full_energy_difference(terms):
    """Within one colour the summed local dH is the exact change of the full energy."""
    t = _tissue_with_length()
    s = pack(t)
    ham = jl.Hamiltonian.from_names(terms)
    p = _params(T=1e12, mc_stepsize=1.0)  # accept (almost) every admissible move
    assert_colour_dh_is_energy_difference(s, ham, p)


def test_single_node_dH_equals_energy_difference_for_random_moves(rng):
    """Fix all but one node: the accepted dH of each random move equals the full difference."""
    t = _tissue_with_length()
    ham = jl.Hamiltonian.from_names(ALL)
    p = _params(T=1e12, mc_stepsize=2.0)
    for trial in range(6):
        v = int(rng.integers(t.n_nodes))
        t2 = t.copy()
        t2.node_fixed[:] = True
        t2.node_fixed[v] = False
        s = pack(t2)
        ref = reference_points(s)
        sums = cell_sums(s, s.data.pos, ref, moments=True)
        g = int(t2.colour[v])
        pos, _, dh, nacc, nprop = colour_batch(s, ham, p, s.data.pos, ref, sums, g,
                                               jax.random.PRNGKey(trial))
        assert int(nprop) == 1
        diff = ham.energy(s, p, pos) - ham.energy(s, p)
        assert float(dh) == pytest.approx(float(diff), rel=1e-9, abs=1e-7)


def test_energy_never_increases_at_zero_temperature():
    t = jl.random_tissue(2, 30)
    t.cell["target_area"] *= 1.3
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = _params(T=0.0)
    e_prev = float(ham.energy(s, p))
    key = jax.random.PRNGKey(0)
    for i in range(15):
        s, st = relax(s, ham, p, jax.random.fold_in(key, i), 2, "fixed")
        e = float(ham.energy(s, p))
        assert e <= e_prev + 1e-9 * abs(e_prev)
        assert float(st.dH) <= 0
        e_prev = e
    assert e_prev < float(ham.energy(pack(t), p))


def _analytic_regular_polygon_area(n, target, lam_a, lam_m, L, w):
    """Minimise H(R) = lam_a (a(R) - A_T)^2 + lam_m n w (l(R) - L)^2 for a regular n-gon."""
    ka = 0.5 * n * np.sin(2 * np.pi / n)  # a = ka R^2
    kl = 2 * np.sin(np.pi / n)  # l = kl R

    def dH(R):
        return (lam_a * 2 * (ka * R * R - target) * 2 * ka * R
                + lam_m * n * w * 2 * (kl * R - L) * kl)

    lo, hi = 1e-3, 1e3
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if dH(mid) < 0 else (lo, mid)
    return ka * lo * lo


def test_relaxed_single_cell_matches_analytic_balance():
    t = jl.one_cell()
    target = 600.0
    t.cell["target_area"][:] = target
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = _params(T=0.0, mc_stepsize=0.05, lambda_length=1.0)
    s, st = relax(s, ham, p, jax.random.PRNGKey(3), 3000, "fixed")
    a = float(cell_areas(s)[0])
    expect = _analytic_regular_polygon_area(10, target, 1.0, 1.0, 3.09017, 2.0)
    assert 300 < expect < target  # the springs hold the cell below its target area
    assert a == pytest.approx(expect, rel=2e-3)


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_checkerboard_and_sequential_agree_in_distribution():
    """Mean energy and area after relaxation at T > 0 agree between colour-batched sweeps and
    one-node-at-a-time sweeps (each node its own colour) over many seeds."""
    base = jl.grid(2, 2, size=6.0, sub=2)
    base.cell["target_area"][:] = 45.0
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = _params(T=20.0, mc_stepsize=0.5, lambda_length=1.0)
    seq = base.copy()
    seq.colour = np.arange(seq.n_nodes, dtype=np.int32)
    s_cb, s_sq = pack(base.copy()), pack(seq)
    assert int(s_cb.graph.n_colours) < int(s_sq.graph.n_colours) == base.n_nodes
    run = jax.jit(jax.vmap(lambda s, k: relax(s, ham, p, k, 40, "fixed")[0], in_axes=(None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    out = {}
    for name, s in (("cb", s_cb), ("seq", s_sq)):
        fin = run(s, keys)
        e = jax.vmap(lambda q: ham.energy(s, p, q))(fin.data.pos)
        a = jax.vmap(lambda q: cell_areas(s, q)[:4].sum())(fin.data.pos)
        out[name] = (np.asarray(e), np.asarray(a))
    for i in range(2):
        x, y = out["cb"][i], out["seq"][i]
        se = np.sqrt(x.var() / len(x) + y.var() / len(y))
        assert abs(x.mean() - y.mean()) < 4 * se, (i, x.mean(), y.mean(), se)


def test_moves_never_invert_or_tangle_polygons_at_high_temperature():
    t = jl.random_tissue(4, 20)
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = _params(T=1e6, mc_stepsize=8.0)  # huge steps, almost everything energetically accepted
    s, st = relax(s, ham, p, jax.random.PRNGKey(0), 30, "fixed")
    assert int(st.accepted) > 0
    jl.unpack_into(s.data, t)
    t.validate()


def test_fixed_nodes_never_move():
    t = jl.grid(3, 3)
    t.node_fixed[::2] = True
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    s2, _ = relax(s, ham, _params(T=100.0), jax.random.PRNGKey(0), 10, "fixed")
    np.testing.assert_array_equal(np.asarray(s2.data.pos)[: t.n_nodes][::2], t.pos[::2])
    assert not np.array_equal(np.asarray(s2.data.pos)[: t.n_nodes], t.pos)


def test_relaxation_criteria_and_cap():
    t = jl.random_tissue(1, 20)
    t.cell["target_area"] *= 2
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    _, st = relax(s, ham, _params(energy_threshold=1e-9), jax.random.PRNGKey(0), 7, "virtualleaf")
    assert int(st.sweeps) == 7 and bool(st.hit_cap)
    _, st = relax(s, ham, _params(energy_threshold=1e12), jax.random.PRNGKey(0), 7, "virtualleaf")
    assert int(st.sweeps) == 1 and not bool(st.hit_cap)
    _, st = relax(s, ham, _params(energy_threshold=1e12), jax.random.PRNGKey(0), 7, "per_node")
    assert int(st.sweeps) == 1


def test_same_seed_bit_identical_different_seed_differs():
    from jaxleaf.mechanics.simulate import Simulation

    def grow(seed):
        t = jl.one_cell()
        sim = Simulation(t, seed=seed)
        sim.run(150)
        return t

    a, b, c = grow(5), grow(5), grow(6)
    assert a.n_nodes == b.n_nodes and np.array_equal(a.pos, b.pos)
    assert not (a.n_nodes == c.n_nodes and np.array_equal(a.pos, c.pos))


def _uses_cell_length_inputs(fn, s):
    """Which of the state's ``target_length`` / ``lambda_length`` the traced program of
    ``fn(state)`` actually reads (dead-code elimination of its jaxpr, nested jits included)."""
    import equinox as eqx
    from jax._src.interpreters import partial_eval as pe

    def f(tl, ll):
        return fn(eqx.tree_at(lambda q: (q.data.target_length, q.data.lambda_length), s, (tl, ll)))

    cj = jax.make_jaxpr(f)(s.data.target_length, s.data.lambda_length)
    _, used = pe.dce_jaxpr(cj.jaxpr, [True] * len(cj.jaxpr.outvars))
    return used, str(cj).count("sqrt")


def test_term_not_enabled_is_not_in_program():
    """A Hamiltonian without cell_length never computes the length term: neither its energy nor
    a relaxation reads the cells' target length or length weight (dead inputs of the traced
    program), while with cell_length both do; the length term adds square roots (the cell
    length and the closed-form eigenvalue) to the energy's program."""
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    ham2 = jl.Hamiltonian.from_names(ALL)
    assert not ham.needs_moments and ham2.needs_moments
    t = jl.grid(2, 2)
    t.cell["target_length"] = np.full(4, 12.0)
    t.cell["lambda_length"] = np.full(4, 2.0)
    s = pack(t)
    p = _params()
    used, n_sqrt = _uses_cell_length_inputs(lambda st: ham.energy(st, p), s)
    used2, n_sqrt2 = _uses_cell_length_inputs(lambda st: ham2.energy(st, p), s)
    assert used == [False, False] and used2 == [True, True]
    assert n_sqrt2 > n_sqrt
    key = jax.random.PRNGKey(0)
    used, _ = _uses_cell_length_inputs(lambda st: relax(st, ham, p, key, 2, "fixed")[0].data.pos, s)
    used2, _ = _uses_cell_length_inputs(
        lambda st: relax(st, ham2, p, key, 2, "fixed")[0].data.pos, s)
    assert used == [False, False] and used2 == [True, True]
    with pytest.raises(ValueError, match="unknown energy term"):
        jl.Hamiltonian.from_names(("area", "bending"))


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_per_node_criterion_scales_with_the_number_of_movable_nodes():
    """``per_node`` stops at the first sweep whose accepted dH / (movable nodes) is above
    -threshold: it takes exactly as many sweeps as ``virtualleaf`` with the threshold times the
    number of movable nodes, and (on this tissue) a different number than ``virtualleaf`` with
    the unscaled threshold, so the scaling is what is tested."""
    t = jl.random_tissue(3, 30)
    t.cell["target_area"] *= 1.6
    t.node_fixed[:5] = True
    s = pack(t)
    n_mov = int(np.sum(~t.node_fixed))
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    key = jax.random.PRNGKey(7)
    K = 20
    # per-sweep accepted dH of the same trajectory (relax folds the sweep index into the key)
    d = [float(relax(s, ham, _params(), key, k, "fixed")[1].last_dH) for k in range(1, K + 1)]
    assert d[0] < -n_mov
    thr = 0.9 * abs(d[4]) / n_mov  # per node: converged after a few sweeps, not after one

    def first(lim):  # sweeps the criterion "dH > -lim" takes (K: hits the cap)
        return next((k + 1 for k, x in enumerate(d) if x > -lim), K)

    want_pn, want_vl = first(thr * n_mov), first(thr)
    assert 3 < want_pn < want_vl
    _, st = relax(s, ham, _params(energy_threshold=thr), key, K, "per_node")
    assert int(st.sweeps) == want_pn and not bool(st.hit_cap)
    _, st = relax(s, ham, _params(energy_threshold=thr * n_mov), key, K, "virtualleaf")
    assert int(st.sweeps) == want_pn
    _, st = relax(s, ham, _params(energy_threshold=thr), key, K, "virtualleaf")
    assert int(st.sweeps) == want_vl


def test_margin_weight_only_on_outline_elements():
    """``rel_perimeter_stiffness`` weighs the elements on the outline, not an interior element
    joining two margin nodes (the wall between two cells of a 2 x 1 grid: one element, both of
    its nodes on the margin; VirtualLeaf's "both nodes on the boundary" test would weigh it too,
    README "Where jaxleaf differs"). Energy by hand, and the exact local dH of moving that
    wall's bottom node, which changes both kinds of element."""
    t = jl.grid(2, 1, size=10.0)
    shared = sorted(set(t.cells[0]) & set(t.cells[1]))
    assert len(shared) == 2 and np.asarray(pack(t).graph.node_boundary)[shared].all()
    L = 3.09017
    ham = jl.Hamiltonian.from_names(("wall_springs",))
    for w in (1.0, 2.0, 3.5):
        p = _params(rel_perimeter_stiffness=w, lambda_length=7.0)
        e = float(ham.energy(pack(t), p))
        # 6 outline elements of length 10, the interior one counted once per cell
        assert e == pytest.approx(7.0 * (6 * w + 2) * (10 - L) ** 2, rel=1e-12)
    bottom = min(shared, key=lambda v: t.pos[v, 1])
    t2 = t.copy()
    t2.node_fixed[:] = True
    t2.node_fixed[bottom] = False
    s = pack(t2)
    p = _params(rel_perimeter_stiffness=3.5, lambda_length=7.0, T=1e12, mc_stepsize=2.0)
    ref = reference_points(s)
    sums = cell_sums(s, s.data.pos, ref, moments=False)
    pos, _, dh, nacc, nprop = colour_batch(s, ham, p, s.data.pos, ref, sums, int(t2.colour[bottom]),
                                           jax.random.PRNGKey(1))
    assert int(nprop) == 1 and int(nacc) == 1
    x = np.asarray(pos)[bottom]
    nbrs = set()
    for r in t.cells:
        if bottom in r:
            i = r.index(bottom)
            nbrs.update((r[i - 1], r[(i + 1) % len(r)]))
    assert len(nbrs) == 3  # two along the bottom outline, one up the interior wall

    def springs(xb):
        tot = 0.0
        for v in nbrs:
            interior = v in shared
            ln = np.hypot(*(xb - t.pos[v]))
            tot += (2 * 1.0 if interior else 3.5) * (ln - L) ** 2
        return 7.0 * tot

    assert float(dh) == pytest.approx(springs(x) - springs(t.pos[bottom]), rel=1e-9)


@pytest.mark.parametrize("proposal", ["disk", "square"])
def test_proposal_distributions(proposal):
    """A single free node at T = 1e12 accepts every small move, so the accepted displacements are
    the proposals: "disk" is uniform in the disk of radius ``mc_stepsize`` (|d| <= r, reaching
    r; E|d|^2 = r^2 / 2; a quarter inside r / 2), "square" uniform in the square of side
    ``mc_stepsize`` (VirtualLeaf's; |dx|, |dy| <= r / 2, E|d|^2 = r^2 / 6)."""
    t = jl.one_cell(n=10, radius=20.0)
    t.node_fixed[1:] = True
    s = pack(t)
    r = 0.8
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = _params(T=1e12, mc_stepsize=r)
    ref = reference_points(s)
    sums = cell_sums(s, s.data.pos, ref, moments=False)
    g = int(t.colour[0])

    def move(key):
        pos, _, _, nacc, _ = colour_batch(s, ham, p, s.data.pos, ref, sums, g, key, proposal)
        return pos[0] - s.data.pos[0], nacc

    n = 4000
    d, acc = jax.jit(jax.vmap(move))(jax.random.split(jax.random.PRNGKey(2), n))
    d = np.asarray(d)
    assert int(np.sum(acc)) == n
    rad = np.hypot(d[:, 0], d[:, 1])
    msq = np.mean(rad ** 2) / r ** 2
    se = np.std(rad ** 2) / r ** 2 / np.sqrt(n)
    if proposal == "disk":
        assert rad.max() <= r * (1 + 1e-12) and rad.max() > 0.98 * r
        assert abs(msq - 0.5) < 4 * se
        assert abs(np.mean(rad < r / 2) - 0.25) < 4 * np.sqrt(0.25 * 0.75 / n)
    else:
        assert np.abs(d).max() <= r / 2 * (1 + 1e-12) and rad.max() > 0.6 * r
        assert abs(msq - 1 / 6) < 4 * se
    assert np.all(np.abs(d.mean(axis=0)) < 4 * d.std(axis=0) / np.sqrt(n))  # no drift


def test_float32_relaxation_stays_valid():
    t = jl.random_tissue(9, 20)
    s = pack(t, dtype=jnp.float32)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    s2, st = relax(s, ham, _params(), jax.random.PRNGKey(0), 20, "fixed")
    assert s2.data.pos.dtype == jnp.float32
    jl.unpack_into(s2.data, t)
    t.validate()


def _screen_cases():
    tiny = jl.hex_tissue(3, 3, radius=10.0)
    tiny.pos = tiny.pos * 1e-3
    tiny.cell["target_area"] = tiny.areas()
    return {
        # huge steps at high temperature: the exact test rejects many moves
        "huge_steps": (jl.random_tissue(4, 20), _params(T=1e6, mc_stepsize=8.0)),
        # cells far smaller than a step: every node is risky, the test runs in every colour
        "tiny_cells": (tiny, _params(edge_rest_length=0.01, T=1.0)),
        # long thin cells: the long walls are within a few steps of each other
        "elongated": (jl.rectangle(width=200.0, height=1.5, nx=60, ny=2), _params(T=10.0)),
        # VirtualLeaf's Tutorial 1B setting: nothing is risky, the test is skipped
        "tutorial_1b": (jl.random_tissue(5, 40), _params()),
    }


@pytest.mark.parametrize("case", [pytest.param("huge_steps", marks=pytest.mark.slow), "tiny_cells",
                                  pytest.param("elongated", marks=pytest.mark.slow),
                                  pytest.param("tutorial_1b", marks=pytest.mark.slow)])
def test_screened_admissibility_makes_the_exact_tests_decisions(case):
    """The screen (a cached distance per node) skips the exact simple-polygon test only where
    it cannot fail: 40 sweeps with and without it make the same accept/reject decisions, so the
    same positions bit for bit; and the cases exercise both sides of the screen."""
    from jaxleaf.mechanics.metropolis import max_step, safe_cache

    t, p = _screen_cases()[case]
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    key = jax.random.PRNGKey(7)
    exact, st_e = relax(s, ham, p, key, 40, "fixed", screen=False)
    screened, st_s = relax(s, ham, p, key, 40, "fixed", screen=True)
    np.testing.assert_array_equal(np.asarray(exact.data.pos), np.asarray(screened.data.pos))
    assert int(st_e.accepted) == int(st_s.accepted) > 0
    risky = int(safe_cache(s, s.data.pos, max_step(p.mc_stepsize, "square")).n_risky)
    if case == "tutorial_1b":  # no colour is risky: the test is skipped in all of them
        assert risky == 0
    elif case == "tiny_cells":  # every colour is
        assert risky == int(s.graph.n_colours)
    if case == "huge_steps":  # the exact test did reject: without it the trajectory differs
        unchecked, _ = relax(s, ham, p, key, 40, "fixed", check_simple=False)
        assert not np.array_equal(np.asarray(unchecked.data.pos), np.asarray(exact.data.pos))


def test_segment_distance_against_dense_sampling(rng):
    """The screen's squared segment distance (0 for crossing segments) against the minimum over
    densely sampled point pairs (an upper bound that converges from above)."""
    from jaxleaf.mechanics.metropolis import _seg_dist2

    seg = rng.normal(size=(200, 4, 2)) * rng.uniform(0.1, 5.0, size=(200, 1, 1))
    seg[:20, 2:] = seg[:20, :2] + 1e-3 * rng.normal(size=(20, 2, 2))  # nearly touching
    d2 = np.asarray(_seg_dist2(*[jnp.asarray(seg[:, i]) for i in range(4)]))
    s = np.linspace(0.0, 1.0, 401)
    p = seg[:, None, 0] + s[None, :, None] * (seg[:, None, 1] - seg[:, None, 0])
    q = seg[:, None, 2] + s[None, :, None] * (seg[:, None, 3] - seg[:, None, 2])
    brute = np.min(np.sum((p[:, :, None] - q[:, None, :]) ** 2, -1), axis=(1, 2))
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1) + np.linalg.norm(
        seg[:, 3] - seg[:, 2], axis=-1)
    assert np.all(d2 <= brute + 1e-12)
    assert np.all(np.sqrt(brute) - np.sqrt(d2) <= length / 400 + 1e-9)
