"""VirtualLeaf2021's wall-element mechanics: the ``wall_elements`` energy term, per-element state,
the plastic update, and the element values through division, yielding, snapshots and LeafML."""

import jax
import numpy as np
import pytest
from helpers import assert_colour_dh_is_energy_difference

import jaxleaf as jl
from jaxleaf.io.leafml import read_leafml, write_leafml
from jaxleaf.io.snapshot import read_snapshot, tissue_diff, write_snapshot
from jaxleaf.mechanics.energy import plastic_base_length
from jaxleaf.mechanics.geometry import cell_areas, cell_sums, reference_points
from jaxleaf.mechanics.metropolis import colour_batch, relax
from jaxleaf.mechanics.topology import divide_cell, yield_walls
from jaxleaf.tissue.packing import Capacity, pack, unpack_into


def _params(**kw):
    base = dict(lambda_length=100.0, T=1.0, mc_stepsize=0.4, rel_perimeter_stiffness=2.0,
                elastic_modulus=50.0, elastic_limit=1.15)
    base.update(kw)
    return jl.MechParams(**base)


def _with_elements(t, seed=0, frac=0.6):
    """Give a random ``frac`` of the elements a stiffness and a base length near their length;
    some get only one of the two (those stay classic springs)."""
    rng = np.random.default_rng(seed)
    topo = t.topology
    M = len(topo.he_node)
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    stiff = np.where(rng.random(M) < frac, rng.uniform(0.2, 3.0, M), np.nan)
    base = np.where(rng.random(M) < 0.8, ln * rng.uniform(0.7, 1.2, M), np.nan)
    t.set_element_arrays(stiff, base)
    return t


@pytest.mark.parametrize("terms", [("wall_elements",), ("area", "wall_elements", "cell_length")])
def test_colour_batch_dH_equals_full_energy_difference(terms):
    t = jl.random_tissue(11, 25)
    t.cell["lambda_length"] = np.full(t.n_cells, 3.0)
    t.cell["target_length"] = np.full(t.n_cells, 25.0)
    _with_elements(t)
    s = pack(t)
    assert np.isfinite(np.asarray(s.data.he_stiffness)).sum() > 10
    ham = jl.Hamiltonian.from_names(terms)
    p = _params(T=1e12, mc_stepsize=1.0)
    assert_colour_dh_is_energy_difference(s, ham, p)


def test_single_node_dH_for_random_moves(rng):
    t = _with_elements(jl.random_tissue(3, 20), seed=1)
    ham = jl.Hamiltonian.from_names(("area", "wall_elements"))
    p = _params(T=1e12, mc_stepsize=2.0)
    for trial in range(6):
        v = int(rng.integers(t.n_nodes))
        t2 = t.copy()
        t2.node_fixed[:] = True
        t2.node_fixed[v] = False
        s = pack(t2)
        ref = reference_points(s)
        sums = cell_sums(s, s.data.pos, ref)
        pos, _, dh, _, nprop = colour_batch(s, ham, p, s.data.pos, ref, sums, int(t2.colour[v]),
                                            jax.random.PRNGKey(trial))
        assert int(nprop) == 1
        diff = ham.energy(s, p, pos) - ham.energy(s, p)
        assert float(dh) == pytest.approx(float(diff), rel=1e-9, abs=1e-7)


def test_without_element_values_it_is_the_classic_springs():
    """VirtualLeaf's WallElement starts with NaN stiffness and base length: classic springs."""
    t = jl.random_tissue(5, 20)
    s = pack(t)
    p = _params()
    e_cl = jl.Hamiltonian.from_names(("area", "wall_springs")).energy(s, p)
    e_we = jl.Hamiltonian.from_names(("area", "wall_elements")).energy(s, p)
    assert float(e_we) == pytest.approx(float(e_cl), rel=1e-14)
    with pytest.raises(ValueError, match="twice"):
        jl.Hamiltonian.from_names(("wall_springs", "wall_elements"))


def test_element_energy_formula_by_hand():
    t = jl.one_cell()
    topo = t.topology
    M = len(topo.he_node)
    stiff = np.full(M, np.nan)
    base = np.full(M, np.nan)
    stiff[0], base[0] = 2.0, 5.0  # the wall-element spring
    base[1] = 5.0  # no stiffness: classic
    t.set_element_arrays(stiff, base)
    s = pack(t)
    p = _params(lambda_length=3.0)
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    L, w = 3.09017, 2.0  # every element of a lone cell is on the margin
    expect = 3.0 * (50.0 * (1 + 2.0) * 5.0 * (ln[0] / 5.0 - 1) ** 2
                    + w * np.sum((ln[1:] - L) ** 2))
    e = jl.Hamiltonian.from_names(("wall_elements",)).energy(s, p)
    assert float(e) == pytest.approx(expect, rel=1e-12)


def _analytic_area(n, target, lam_a, lam_m, k, stiff, b):
    """Minimise lam_a (a(R) - A_T)^2 + lam_m n k (1 + s) b (l(R) / b - 1)^2 (regular n-gon)."""
    ka = 0.5 * n * np.sin(2 * np.pi / n)
    kl = 2 * np.sin(np.pi / n)

    def dH(R):
        return (lam_a * 2 * (ka * R * R - target) * 2 * ka * R
                + lam_m * n * k * (1 + stiff) * 2 * (kl * R / b - 1) * kl)

    lo, hi = 1e-3, 1e3
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if dH(mid) < 0 else (lo, mid)
    return ka * lo * lo, kl * lo


def test_relaxed_single_cell_matches_analytic_balance():
    t = jl.one_cell()
    target = 400.0
    t.cell["target_area"][:] = target
    M = len(t.topology.he_node)
    t.set_element_arrays(np.full(M, 1.0), np.full(M, 6.0))
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_elements"))
    p = _params(T=0.0, mc_stepsize=0.05, lambda_length=50.0)
    s, _ = relax(s, ham, p, jax.random.PRNGKey(3), 2000, "fixed")
    a = float(cell_areas(s)[0])
    expect, l_eq = _analytic_area(10, target, 1.0, 50.0, 50.0, 1.0, 6.0)
    assert l_eq < 1.15 * 6.0  # no plastic growth at the balance
    assert 300 < expect < target
    assert a == pytest.approx(expect, rel=2e-3)
    np.testing.assert_array_equal(np.asarray(s.data.he_base_length)[:M], 6.0)


def test_plastic_update():
    """Mesh::WallRelaxation: stretched past the elastic limit or unset -> l / elastic_limit."""
    t = jl.one_cell()
    M = len(t.topology.he_node)
    ln = np.hypot(*(t.pos[t.topology.he_next] - t.pos[t.topology.he_node]).T)
    base = ln / np.array([1.0, 1.1, 1.2, 1.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    base[4] = np.nan
    t.set_element_arrays(np.full(M, 1.0), base)
    s = pack(t)
    p = _params()
    new = np.asarray(plastic_base_length(s, p))[:M]
    expect = base.copy()
    expect[[2, 3, 4]] = ln[[2, 3, 4]] / 1.15
    np.testing.assert_allclose(new, expect, rtol=1e-14)
    # relax applies it before every sweep: with (almost) no moves, after one sweep
    s1, _ = relax(s, jl.Hamiltonian.from_names(("area", "wall_elements")), _params(T=0.0,
                  mc_stepsize=1e-9), jax.random.PRNGKey(0), 1, "fixed")
    np.testing.assert_allclose(np.asarray(s1.data.he_base_length)[:M], expect, rtol=1e-9)
    # not carried where no term reads the elements
    s2, _ = relax(s, jl.Hamiltonian.from_names(("area", "wall_springs")), p,
                  jax.random.PRNGKey(0), 1, "fixed")
    np.testing.assert_array_equal(np.asarray(s2.data.he_base_length),
                                  np.asarray(s.data.he_base_length))
    # and back to the host
    t1 = t.copy()
    unpack_into(s1.data, t1)
    np.testing.assert_allclose(t1.element_arrays()[1], expect, rtol=1e-9)


def test_padding_does_not_change_energy_or_plastic_update():
    t = _with_elements(jl.random_tissue(7, 20), seed=2)
    p = _params()
    ham = jl.Hamiltonian.from_names(("area", "wall_elements"))
    s1 = pack(t)
    s2 = pack(t, Capacity(*[2 * c for c in s1.capacity]))
    assert float(ham.energy(s1, p)) == pytest.approx(float(ham.energy(s2, p)), rel=1e-13)
    m = len(t.topology.he_node)
    np.testing.assert_array_equal(np.asarray(plastic_base_length(s1, p))[:m],
                                  np.asarray(plastic_base_length(s2, p))[:m])
    g = jax.grad(lambda x: ham.energy(s2, p, x))(s2.data.pos)
    assert np.all(np.isfinite(np.asarray(g)))


def test_yielding_and_division_carry_element_values():
    t = jl.one_cell()
    M = len(t.topology.he_node)
    t.set_element_arrays(np.arange(M, dtype=float) + 1.0, np.full(M, 4.0))
    # yielding: a stretched element splits at its midpoint, halves keep the stiffness and share
    # the base length (VirtualLeaf2021 Node::splittWallElementsBetween)
    t.pos[1] += (t.pos[1] - t.pos[0]) * 0.8
    a, b = t.cells[0][0], t.cells[0][1]
    new = yield_walls(t, 1.3 * 6.18034)
    assert len(new) == 1
    v = new[0]
    assert (a, b) not in t.elements
    assert t.elements[(a, v)] == (1.0, 2.0) and t.elements[(v, b)] == (1.0, 2.0)
    # division without elastic_limit (runs without wall_elements, which never read the values):
    # cut-point halves share by length; the new wall's elements are unset
    t2 = jl.grid(2, 1, 10.0)
    topo = t2.topology
    M2 = len(topo.he_node)
    t2.set_element_arrays(np.full(M2, 2.0), np.full(M2, 10.0))
    before = dict(t2.elements)
    r = divide_cell(t2, 0, 3.09017)
    assert r is not None
    total = {}
    for (p_, q_), (st, bl) in t2.elements.items():
        assert st == 2.0
        total[(p_, q_)] = bl
    # every old element's base length is conserved over its pieces
    assert sum(total.values()) == pytest.approx(sum(v[1] for v in before.values()))
    stiff, base = t2.element_arrays()
    assert np.isnan(stiff).sum() >= 2  # the new wall, both sides
    t2.validate()


def test_snapshot_round_trip_and_old_snapshots(tmp_path):
    t = _with_elements(jl.random_tissue(4, 12), seed=3)
    p = write_snapshot(tmp_path / "a.npz", t)
    t2 = read_snapshot(p)
    assert tissue_diff(t, t2) == []
    assert t2.elements.keys() == t.elements.keys()
    # a snapshot without the arrays (older jaxleaf) reads with every element unset
    z = dict(np.load(p))
    del z["element_stiffness"], z["element_base_length"]
    np.savez(tmp_path / "old.npz", **z)
    t3 = read_snapshot(tmp_path / "old.npz")
    assert t3.elements == {}


def test_leafml_round_trip_of_element_values(tmp_path):
    t = _with_elements(jl.random_tissue(4, 12), seed=4)
    f = write_leafml(tmp_path / "a.xml", t)
    text = f.read_text()
    assert 'stiffness="nan"' in text or 'base_length="nan"' in text
    t2 = read_leafml(f)
    s1, b1 = t.element_arrays()
    s2, b2 = t2.element_arrays()
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(b1, b2)
    # a file without element attributes: every element unset
    t0 = jl.random_tissue(4, 12)
    t4 = read_leafml(write_leafml(tmp_path / "b.xml", t0))
    assert t4.elements == {}


def test_compatibility_level_maps_to_effects():
    from jaxleaf.io.leafml import mechanics_terms

    assert mechanics_terms({"compatibility_level": 0}) == ("area", "wall_springs")
    # levels asking for wall sliding (& 3) map the same and say in one warning that it is missing
    for level, terms in ((65535, ("area", "wall_elements")), (2, ("area", "wall_springs")),
                         (None, ("area", "wall_elements"))):  # None: VirtualLeaf2021's 0xFFFF
        with pytest.warns(UserWarning, match="wall sliding"):
            got = mechanics_terms({} if level is None else {"compatibility_level": level})
        assert got == terms


def test_scene_with_wall_elements_grows_with_plastic_base_lengths(tmp_path):
    """A scene enables the term; its device loop applies the plastic update (every element of a
    tissue without values gets ``l / elastic_limit`` before the first sweep, as VirtualLeaf's
    first WallRelaxation)."""
    from jaxleaf.scene.scene import SceneError

    f = tmp_path / "s.toml"
    f.write_text('[effects]\nenabled = ["area", "wall_elements", "growth", "division", '
                 '"yielding"]\n[mechanics]\nelastic_limit = 1.2\n[growth]\n'
                 'cell_expansion_rate = 40.0\n[run]\nsteps = 3\n')
    sim = jl.load_scene(f).simulation()
    assert float(sim.params.elastic_limit) == 1.2
    sim.run(6)
    t = sim.tissue
    stiff, base = t.element_arrays()
    assert np.isnan(stiff).all()
    assert np.isfinite(base).sum() > len(base) // 2
    ln = np.hypot(*(t.pos[t.topology.he_next] - t.pos[t.topology.he_node]).T)
    ok = np.isfinite(base)
    assert np.all(base[ok] > 0) and np.all(ln[ok] < 5 * 1.2 * base[ok])
    f.write_text('[effects]\nenabled = ["area", "wall_springs", "wall_elements"]\n')
    with pytest.raises(SceneError, match="twice"):
        jl.load_scene(f)


def _stack(h):
    """Three cells stacked bottom to top, 14 wide; the middle one ``h`` tall, with an extra
    node (8) on its bottom wall at x = -3, so the vertical cut at x = 0 splits the element
    8 -> 3 at 3/10 of its length. Element values chosen to tell every source apart."""
    nan = np.nan
    y0, y1 = -h / 2, h / 2
    pos = [(-7, y0 - 10), (7, y0 - 10), (-7, y0), (7, y0), (-7, y1), (7, y1), (-7, y1 + 10),
           (7, y1 + 10), (-3, y0)]
    cells = [[0, 1, 3, 8, 2], [2, 8, 3, 5, 4], [4, 5, 7, 6]]
    t = jl.Tissue(pos=np.array(pos, float), cells=cells)
    el = {(a, b): (1.5, 1.0) for r in cells for a, b in zip(r, r[1:] + r[:1])}
    el.update({(8, 3): (2.0, 7.0), (3, 8): (nan, 6.0), (5, 4): (nan, 9.0), (4, 5): (3.0, 8.0),
               (3, 5): (0.7, 10.0), (4, 2): (0.8, 10.0), (2, 8): (0.9, 4.0)})
    t.elements = el
    return t


# Expected values worked out by hand from VirtualLeaf2021's src/GUI/cell.cpp
# Cell::splittWallElementsBetween and src/Library/wallelementinfo.cpp (see
# jaxleaf/mechanics/division_elements.py). The cut makes node 9 = (0, y0) on 8 -> 3 and 10 =
# (0, y1) on 5 -> 4; VirtualLeaf's daughter is cell 1 ([9, 3, 5, 10, ...]), its parent cell 3
# ([10, 4, 2, 8, 9, ...]); r = |8 9| / |8 3| = 0.3. updateFrom(old, f) gives (s, s * f) with
# s = old stiffness, or 1 where NaN (the base_length = stiffness slip); updateBaseLength gives
# base length / 1.15.
_L = 1.15
_EXPECT = {
    # h = 10: the new wall has one interior node, 11 = (0, 0).
    10.0: {
        # first cut (node 9), forward branch: old parent element 8 -> 3 = (2, 7), old
        # bottom-cell element 3 -> 8 = (NaN, 6), so stiffness 1 there; the bottom cell gets
        # r on 3 -> 9, as written in VirtualLeaf (not 1 - r)
        (8, 9): (2.0, 0.6), (9, 3): (2.0, 1.4), (3, 9): (1.0, 0.3), (9, 8): (1.0, 0.7),
        (9, 11): (np.nan, 5 / _L), (11, 9): (np.nan, 5 / _L),
        # second cut (node 10): the parent's element at 11 does not exist yet, so the reverse
        # branch runs with ratio |11 10| / (2 |11 10|) = 1/2 on the old 5 -> 4 = (NaN, 9);
        # the cell across (VirtualLeaf's first other owner of node 4) is the outline, so the
        # top cell keeps 4 -> 10 = old 4 -> 5 and gets nothing on 10 -> 5
        (10, 4): (1.0, 0.5), (5, 10): (1.0, 0.5), (11, 10): (np.nan, 5 / _L),
        (10, 11): (np.nan, 5 / _L), (4, 10): (3.0, 8.0), (10, 5): None,
        # the parent keeps its values, the daughter loses those it takes over
        (4, 2): (0.8, 10.0), (2, 8): (0.9, 4.0), (3, 5): None,
    },
    # h = 4: no interior node (floor(4 / 3.09017 / 4 + 0.5) = 0)
    4.0: {
        (8, 9): (2.0, 0.6), (9, 3): (2.0, 1.4), (3, 9): (1.0, 0.3),
        # second cut: the parent's element at 9 (9 -> 10, made by the first cut) exists, so
        # the forward branch runs on the new wall itself, from it (stiffness NaN -> 1) with
        # ratio 1/2, and the other cell is node 9's first other owner, the bottom cell, whose
        # 9 -> 8 gets (1, 1/2) over the first cut's (1, 0.7)
        (9, 10): (1.0, 0.5), (10, 9): (1.0, 0.5), (9, 8): (1.0, 0.5),
        (10, 4): (np.nan, 7 / _L), (5, 10): (np.nan, 7 / _L), (4, 10): (3.0, 8.0),
        (10, 5): None, (4, 2): (0.8, 10.0), (2, 8): (0.9, 4.0), (3, 5): None,
    },
}


@pytest.mark.parametrize("h", [10.0, 4.0])
def test_division_sets_cut_point_elements_as_virtualleaf(h):
    t = _stack(h)
    r = divide_cell(t, 1, 3.09017, elastic_limit=_L)
    assert r is not None
    assert t.cells[1][:4] == [9, 3, 5, 10] and t.cells[3][:5] == [10, 4, 2, 8, 9]
    assert np.allclose(t.pos[9], (0, -h / 2)) and np.allclose(t.pos[10], (0, h / 2))
    got = {k: t.elements.get(k) for k in _EXPECT[h]}
    for k, want in _EXPECT[h].items():
        if want is None:
            assert got[k] is None, (k, got[k])
        else:
            assert got[k] is not None, k
            np.testing.assert_allclose(got[k], want, rtol=1e-12, err_msg=str(k))
    # untouched elements keep their values; the split elements' keys are gone
    assert t.elements[(0, 1)] == (1.5, 1.0) and t.elements[(5, 7)] == (1.5, 1.0)
    assert not {(8, 3), (3, 8), (5, 4), (4, 5)} & set(t.elements)
    t.validate()
    # without elastic_limit (classic runs) the halves share the parent's values by length
    t2 = _stack(h)
    divide_cell(t2, 1, 3.09017)
    assert t2.elements[(8, 9)] == pytest.approx((2.0, 2.1))
    assert t2.elements[(9, 3)] == pytest.approx((2.0, 4.9))
    assert (9, 11 if h == 10.0 else 10) not in t2.elements


def test_division_rule_then_exact_dH_and_plastic_update():
    """Elements stiffened by divisions (and their slipped base lengths) keep the corner dH an
    exact energy difference; the next plastic update replaces a slipped base length wherever
    the element is longer than elastic_limit times it."""
    t = _with_elements(jl.random_tissue(12, 25), seed=5, frac=0.3)
    assert not (t.element_arrays()[0] == 1.0).any()
    for c in (0, 3, 7, 11):
        divide_cell(t, c, 3.09017, elastic_limit=1.15)
    t.validate()
    stiff, base = t.element_arrays()
    assert (stiff == 1.0).any()  # the cell wall stiffness a NaN stiffness falls back to
    s = pack(t)
    ham = jl.Hamiltonian.from_names(("area", "wall_elements"))
    p = _params(T=1e12, mc_stepsize=1.0)
    assert_colour_dh_is_energy_difference(s, ham, p)
    m = len(t.topology.he_node)
    ln = np.hypot(*(t.pos[t.topology.he_next] - t.pos[t.topology.he_node]).T)
    new = np.asarray(plastic_base_length(s, p))[:m]
    # (the new wall's base lengths, l / 1.15 at the division, sit on the threshold: either)
    b = np.nan_to_num(base, nan=np.inf)
    fin = np.isfinite(base)
    long, short = fin & (ln > 1.15 * b * (1 + 1e-9)), fin & (ln < 1.15 * b * (1 - 1e-9))
    assert long.any() and short.any()
    np.testing.assert_allclose(new[long], ln[long] / 1.15, rtol=1e-12)
    np.testing.assert_array_equal(new[short], base[short])
    np.testing.assert_allclose(new[fin], np.maximum(base, ln / 1.15)[fin], rtol=1e-12)


def test_simulation_uses_the_division_rule_only_with_wall_elements(tmp_path):
    f = tmp_path / "s.toml"
    for spring, want in (("wall_elements", 4), ("wall_springs", 0)):
        f.write_text(f'[effects]\nenabled = ["area", "{spring}", "growth", "division"]\n')
        sim = jl.load_scene(f).simulation()
        changed, divs = sim.update_topology(np.ones(sim.tissue.n_cells, bool), yielding=False)
        assert changed and len(divs) == 1
        stiff, _ = sim.tissue.element_arrays()
        # one cell on its own: both cuts on the outline, two stiffened halves per cut
        assert np.isfinite(stiff).sum() == want
        if want:
            assert np.all(stiff[np.isfinite(stiff)] == 1.0)
