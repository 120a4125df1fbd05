"""VirtualLeaf2021's per-corner wall-element rule (``WallElements(rule="virtualleaf_corner")``,
scene key ``mechanics.element_rule``): its corner dH against a transcription of the C++ of
src/GUI/mesh.cpp ``Mesh::DisplaceNodes`` / ``calculateWallStiffness`` / ``extractWallData``,
its equality with the per-element rule where every element or none has its values, and what
refuses it (the equilibrium solver, shape fits, scenes without ``wall_elements``)."""

import jax
import numpy as np
import pytest
from helpers import CONFIGS

import jaxleaf as jl
from jaxleaf.mechanics.geometry import cell_sums, reference_points
from jaxleaf.mechanics.metropolis import colour_batch
from jaxleaf.tissue.packing import pack

K, LAM, L_T, W_MARGIN = 50.0, 3.0, 3.09017, 2.0


def _params(**kw):
    base = dict(lambda_length=LAM, T=1e12, mc_stepsize=2.0, rel_perimeter_stiffness=W_MARGIN,
                elastic_modulus=K, elastic_limit=1.15, edge_rest_length=L_T)
    base.update(kw)
    return jl.MechParams(**base)


def _vl_extract(stiffness, base_length):
    """``extractWallData``: the weight starts at 1 and the base length at 0; both grow only
    for a non-NaN stiffness (a NaN base length then makes the sum NaN)."""
    w, bl = 1.0, 0.0
    if not np.isnan(stiffness):
        w += stiffness
        bl += base_length
    return w, bl


def _vl_corner_dh(old_p, new_p, i_min_1, i_plus_1, e_prev, e_next, w1, w2):
    """``length_dh`` of one (cell, node) in ``Mesh::DisplaceNodes``, as written in the C++
    (``cell_w`` = 1); ``e_prev``/``e_next`` = (stiffness, base length) of the elements
    ``i_min_1 -> node`` (``isTo``) and ``node -> i_plus_1`` (``isFrom``); ``w1``/``w2`` the
    classic (margin) weights."""
    old_l1, old_l2 = np.linalg.norm(old_p - i_min_1), np.linalg.norm(old_p - i_plus_1)
    new_l1, new_l2 = np.linalg.norm(new_p - i_min_1), np.linalg.norm(new_p - i_plus_1)
    w_w1, bl_minus_1 = _vl_extract(*e_prev)
    w_w2, bl_plus_1 = _vl_extract(*e_next)
    if bl_minus_1 > 0 and bl_plus_1 > 0:  # NaN > 0 is false, as in C++
        w1, w2 = w_w1, w_w2
        return (K * w1 * bl_minus_1 * ((new_l1 / bl_minus_1 - 1) ** 2
                                       - (old_l1 / bl_minus_1 - 1) ** 2)
                + K * w2 * bl_plus_1 * ((new_l2 / bl_plus_1 - 1) ** 2
                                        - (old_l2 / bl_plus_1 - 1) ** 2))
    return (2 * L_T * (w1 * (old_l1 - new_l1) + w2 * (old_l2 - new_l2))
            + w1 * (new_l1 ** 2 - old_l1 ** 2) + w2 * (new_l2 ** 2 - old_l2 ** 2))


def _kind(e):
    """``"both"``-side test of one element: its own formula may apply (stiffness and a
    positive base length)."""
    s, b = e
    return bool(np.isfinite(s) and np.isfinite(b) and b > 0)


def _colour_move(t, ham, g, key):
    """One Metropolis batch of colour ``g`` (every node of that colour proposes a move; they
    share no cell, so the batch dH is the sum of their corner changes; T = 1e12 accepts all):
    (old positions, new positions, batch dH, state)."""
    s = pack(t)
    ref = reference_points(s)
    sums = cell_sums(s, s.data.pos, ref, moments=ham.needs_moments)
    pos, _, dh, nacc, nprop = colour_batch(s, ham, _params(), s.data.pos, ref, sums, g, key)
    assert int(nprop) > 3 and int(nacc) == int(nprop)
    n = t.n_nodes
    return np.asarray(s.data.pos)[:n], np.asarray(pos)[:n], float(dh), s


def _random_elements(t, rng):
    """Per element: both values, only a stiffness, only a base length (finite or 0), or none."""
    topo = t.topology
    M = len(topo.he_node)
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    kind = rng.integers(0, 5, M)
    stiff = np.where((kind == 0) | (kind == 1) | (kind == 4), rng.uniform(0.2, 3.0, M), np.nan)
    base = np.where(kind <= 2, ln * rng.uniform(0.7, 1.3, M), np.nan)
    base = np.where(kind == 4, 0.0, base)  # a zero base length: not "> 0", classic
    t.set_element_arrays(stiff, base)
    return stiff, base


def test_corner_dH_matches_the_cpp_transcription():
    t = jl.random_tissue(3, 20)
    topo = t.topology
    ham = jl.Hamiltonian.from_names(("wall_elements",), element_rule="virtualleaf_corner")
    seen = {0: 0, 1: 0, 2: 0}  # corners with 0, 1, 2 elements that have their own formula
    for trial in range(4):
        stiff, base = _random_elements(t, np.random.default_rng(trial))
        old, new, dh, _ = _colour_move(t, ham, 0, jax.random.PRNGKey(trial))
        moved = np.flatnonzero(np.any(old != new, axis=1))
        assert moved.size > 3
        expect = 0.0
        for v in moved:
            for m in np.flatnonzero(topo.he_node == v):  # one corner per cell owning v
                mp = topo.he_previ[m]  # the element he_prev -> v
                e_prev, e_next = (stiff[mp], base[mp]), (stiff[m], base[m])
                w1 = W_MARGIN if topo.he_twin[mp] < 0 else 1.0
                w2 = W_MARGIN if topo.he_twin[m] < 0 else 1.0
                expect += _vl_corner_dh(old[v], new[v], old[topo.he_prev[m]],
                                        old[topo.he_next[m]], e_prev, e_next, w1, w2)
                seen[_kind(e_prev) + _kind(e_next)] += 1
        assert dh == pytest.approx(LAM * expect, rel=1e-9, abs=1e-9)
    assert min(seen.values()) > 0, seen  # all three cases were checked


def test_equals_per_element_when_all_or_no_elements_are_set(rng):
    t = jl.random_tissue(5, 20)
    topo = t.topology
    M = len(topo.he_node)
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    cases = {"none": (np.full(M, np.nan), np.full(M, np.nan)),
             "all": (rng.uniform(0.2, 3.0, M), ln * rng.uniform(0.7, 1.3, M))}
    terms = ("area", "wall_elements")
    per = jl.Hamiltonian.from_names(terms)
    cor = jl.Hamiltonian.from_names(terms, element_rule="virtualleaf_corner")
    for name, (stiff, base) in cases.items():
        t.set_element_arrays(stiff, base)
        for g in range(2):
            key = jax.random.PRNGKey(g)
            _, x1, d1, s = _colour_move(t, per, g, key)
            _, x2, d2, _ = _colour_move(t, cor, g, key)
            np.testing.assert_array_equal(x1, x2)  # the same proposals, all accepted
            assert d2 == pytest.approx(d1, rel=1e-12, abs=1e-12), name
        # the reported energy is the per-element one
        assert float(cor.energy(s, _params())) == float(per.energy(s, _params()))


def test_mixed_corner_differs_from_per_element():
    """Where each corner has one element with its values and one without, the per-corner rule
    uses the classic springs for both: exactly WallSprings' dH, not the per-element dH (the
    two options differ)."""
    t = jl.random_tissue(3, 20)
    topo = t.topology
    M = len(topo.he_node)
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    stiff, base = np.full(M, np.nan), np.full(M, np.nan)
    pack(t)  # colours the nodes
    m = np.flatnonzero(t.colour[topo.he_node] == 0)
    assert m.size > 10
    stiff[m], base[m] = 2.0, 0.8 * ln[m]  # elements leaving colour-0 nodes: set, others unset
    t.set_element_arrays(stiff, base)
    key = jax.random.PRNGKey(0)
    d = {}
    for name, terms, rule in (("per", ("wall_elements",), "per_element"),
                              ("cor", ("wall_elements",), "virtualleaf_corner"),
                              ("classic", ("wall_springs",), "per_element")):
        _, _, d[name], _ = _colour_move(t, jl.Hamiltonian.from_names(terms, rule), 0, key)
    assert d["cor"] == pytest.approx(d["classic"], rel=1e-12)
    assert abs(d["cor"] - d["per"]) > 1e-3 * abs(d["per"])


def test_exact_dH_flag_and_what_refuses_the_corner_rule(tmp_path):
    cor = jl.Hamiltonian.from_names(("area", "wall_elements"), element_rule="virtualleaf_corner")
    assert not cor.exact_dH
    assert jl.Hamiltonian.from_names(("area", "wall_elements")).exact_dH
    # without wall_elements the rule has nothing to act on: the Hamiltonian is exact
    assert jl.Hamiltonian.from_names(("area", "wall_springs"), "virtualleaf_corner").exact_dH
    with pytest.raises(ValueError, match="unknown wall-element rule"):
        jl.Hamiltonian.from_names(("wall_elements",), element_rule="per_corner")
    from jaxleaf.mechanics.equilibrium import EquilibriumSolver

    jl.enable_x64()
    with pytest.raises(ValueError, match="has none"):
        EquilibriumSolver.for_state(pack(jl.one_cell()), cor)


def test_scene_key(tmp_path):
    from jaxleaf.scene.scene import SceneError, load_scene

    f = tmp_path / "s.toml"
    f.write_text('[effects]\nenabled = ["area", "wall_elements"]\n'
                 '[mechanics]\nelement_rule = "virtualleaf_corner"\n')
    sc = load_scene(f)
    assert sc.mechanics_options().element_rule == "virtualleaf_corner"
    sim = sc.simulation(sc.initial_tissue())  # the option reaches the run's Hamiltonian
    assert [t.rule for t in sim.ham.terms if hasattr(t, "rule")] == ["virtualleaf_corner"]
    assert load_scene(f, **{"mechanics.element_rule": "per_element"}
                      ).mechanics_options().element_rule == "per_element"
    f.write_text('[effects]\nenabled = ["area", "wall_springs"]\n'
                 '[mechanics]\nelement_rule = "virtualleaf_corner"\n')
    with pytest.raises(SceneError, match="mechanics.element_rule.*needs effect"):
        load_scene(f)
    f.write_text('[effects]\nenabled = ["area", "wall_elements"]\n'
                 '[mechanics]\nelement_rule = "corner"\n')
    with pytest.raises(SceneError, match="mechanics.element_rule"):
        load_scene(f)


def test_shape_fit_refuses_the_corner_rule():
    """A shape fit polishes tissues to the energy minimum: with the per-corner rule there is
    none, so setting it up fails with one line naming the key (the CLI exits 2 on it)."""

    from jaxleaf.errors import FitError
    from jaxleaf.fitting.config import _shape_inputs, load_fit

    cfg = load_fit(CONFIGS / "fit_shape.toml",
                   sets=['effects.enabled=["area", "wall_elements"]',
                         'mechanics.element_rule="virtualleaf_corner"'])
    with pytest.raises(FitError, match="element_rule.*no energy to minimise"):
        _shape_inputs(cfg)
