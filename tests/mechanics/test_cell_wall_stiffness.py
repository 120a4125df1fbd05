"""VirtualLeaf2021's per-cell wall stiffness ``cell_w`` (``CellBase::wall_stiffness``, default 1;
``Tissue.cell["wall_stiffness"]``, ``Data.wall_stiffness``): the factor on the springs of a
cell's own elements in both spring terms (src/GUI/mesh.cpp ``Mesh::DisplaceNodes``).

What is tested: the Metropolis dH equals the full energy difference with non-uniform ``cell_w``
(classic and wall-element terms); the full energy against a by-hand sum; the per-corner rule
against a transcription of the C++ with its ``cell_w``; a uniform ``cell_w`` scales the spring
energy; divisions, snapshots (old ones read with 1), LeafML (not written, as VirtualLeaf), the
tissue check, and a model's host hook reaching the device state. ``cell_w`` = 1 bit for bit:
tests/mechanics/test_bitwise.py (whose references predate the field).
"""

import jax
import numpy as np
import pytest
from helpers import assert_colour_dh_is_energy_difference

import jaxleaf as jl
from jaxleaf.io.leafml import read_leafml, write_leafml
from jaxleaf.io.snapshot import read_snapshot, tissue_diff, write_snapshot
from jaxleaf.mechanics.geometry import cell_sums, reference_points
from jaxleaf.mechanics.metropolis import colour_batch
from jaxleaf.mechanics.topology import divide_cell
from jaxleaf.tissue.packing import pack

K, LAM, L_T, W_MARGIN = 50.0, 100.0, 3.09017, 2.0


def _params(**kw):
    base = dict(lambda_length=LAM, T=1e12, mc_stepsize=1.0, rel_perimeter_stiffness=W_MARGIN,
                elastic_modulus=K, elastic_limit=1.15, edge_rest_length=L_T)
    base.update(kw)
    return jl.MechParams(**base)


def _elements(t, seed=0):
    """A random 60 % of the elements get a stiffness, 80 % a base length near their length."""
    rng = np.random.default_rng(seed)
    topo = t.topology
    M = len(topo.he_node)
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    stiff = np.where(rng.random(M) < 0.6, rng.uniform(0.2, 3.0, M), np.nan)
    base = np.where(rng.random(M) < 0.8, ln * rng.uniform(0.7, 1.2, M), np.nan)
    t.set_element_arrays(stiff, base)
    return stiff, base


def _cell_w(t, seed=0):
    """Non-uniform wall stiffness, one cell at 0 (a cell whose walls have no springs)."""
    w = np.random.default_rng(seed).uniform(0.2, 3.0, t.n_cells)
    w[0] = 0.0
    t.cell["wall_stiffness"] = w
    return w


@pytest.mark.parametrize("terms", [("wall_springs",), ("wall_elements",),
                                   ("area", "wall_elements", "cell_length")])
def test_dH_equals_full_energy_difference_with_cell_w(terms):
    t = jl.random_tissue(11, 25)
    t.cell["lambda_length"] = np.full(t.n_cells, 3.0)
    t.cell["target_length"] = np.full(t.n_cells, 25.0)
    _elements(t)
    _cell_w(t)
    s = pack(t)
    assert np.unique(np.asarray(s.data.wall_stiffness)[: t.n_cells]).size == t.n_cells
    ham = jl.Hamiltonian.from_names(terms)
    p = _params()
    assert_colour_dh_is_energy_difference(s, ham, p)


def _by_hand(t, stiff, base, cw, elements: bool) -> float:
    """lambda_M sum over directed elements of cell_w of the owning cell times the element's
    energy (its own formula where stiffness and a positive base length are set)."""
    topo = t.topology
    ln = np.hypot(*(t.pos[topo.he_next] - t.pos[topo.he_node]).T)
    w = np.where(topo.he_twin < 0, W_MARGIN, 1.0)
    e = w * (ln - L_T) ** 2
    if elements:
        own = np.isfinite(stiff) & np.isfinite(base) & (np.nan_to_num(base) > 0)
        b = np.where(own, base, 1.0)
        e = np.where(own, K * (1 + np.nan_to_num(stiff)) * b * (ln / b - 1) ** 2, e)
    return LAM * float(np.sum(cw[topo.he_cell] * e))


@pytest.mark.parametrize("term", ["wall_springs", "wall_elements"])
def test_full_energy_by_hand_and_uniform_scaling(term):
    t = jl.random_tissue(5, 16)
    stiff, base = _elements(t, seed=2)
    ham = jl.Hamiltonian.from_names((term,))
    p = _params()
    e1 = float(ham.energy(pack(t), p))  # default cell_w = 1
    cw = _cell_w(t, seed=3)
    got = float(ham.energy(pack(t), p))
    assert got == pytest.approx(_by_hand(t, stiff, base, cw, term == "wall_elements"), rel=1e-12)
    assert got != pytest.approx(e1, rel=1e-3)
    t.cell["wall_stiffness"] = np.full(t.n_cells, 2.5)
    assert float(ham.energy(pack(t), p)) == pytest.approx(2.5 * e1, rel=1e-12)


def _vl_length_dh(old_p, new_p, i_min_1, i_plus_1, e_prev, e_next, w1, w2, cell_w):
    """``length_dh`` of one (cell, node) in ``Mesh::DisplaceNodes`` (src/GUI/mesh.cpp) as
    written, with its ``cell_w``: ``w1 = w1 * cell_w`` (margin weights), then, where both
    elements have a positive base length, ``w1 = cell_w * w_w1`` (``extractWallData``)."""
    old_l1, old_l2 = np.linalg.norm(old_p - i_min_1), np.linalg.norm(old_p - i_plus_1)
    new_l1, new_l2 = np.linalg.norm(new_p - i_min_1), np.linalg.norm(new_p - i_plus_1)
    w1, w2 = w1 * cell_w, w2 * cell_w

    def extract(stiffness, base_length):
        w, bl = 1.0, 0.0
        if not np.isnan(stiffness):
            w += stiffness
            bl += base_length
        return w, bl

    w_w1, bl1 = extract(*e_prev)
    w_w2, bl2 = extract(*e_next)
    if bl1 > 0 and bl2 > 0:
        w1, w2 = cell_w * w_w1, cell_w * w_w2
        return (K * w1 * bl1 * ((new_l1 / bl1 - 1) ** 2 - (old_l1 / bl1 - 1) ** 2)
                + K * w2 * bl2 * ((new_l2 / bl2 - 1) ** 2 - (old_l2 / bl2 - 1) ** 2))
    return (2 * L_T * (w1 * (old_l1 - new_l1) + w2 * (old_l2 - new_l2))
            + w1 * (new_l1 ** 2 - old_l1 ** 2) + w2 * (new_l2 ** 2 - old_l2 ** 2))


def test_corner_rule_with_cell_w_matches_the_cpp_transcription():
    t = jl.random_tissue(3, 20)
    topo = t.topology
    stiff, base = _elements(t, seed=4)
    cw = _cell_w(t, seed=5)
    ham = jl.Hamiltonian.from_names(("wall_elements",), element_rule="virtualleaf_corner")
    s = pack(t)
    ref = reference_points(s)
    sums = cell_sums(s, s.data.pos, ref)
    pos, _, dh, nacc, nprop = colour_batch(s, ham, _params(mc_stepsize=2.0), s.data.pos, ref,
                                           sums, 0, jax.random.PRNGKey(7))
    assert int(nprop) > 3 and int(nacc) == int(nprop)
    old, new = np.asarray(s.data.pos)[: t.n_nodes], np.asarray(pos)[: t.n_nodes]
    expect = 0.0
    for v in np.flatnonzero(np.any(old != new, axis=1)):
        for m in np.flatnonzero(topo.he_node == v):
            mp = topo.he_previ[m]
            w1 = W_MARGIN if topo.he_twin[mp] < 0 else 1.0
            w2 = W_MARGIN if topo.he_twin[m] < 0 else 1.0
            expect += _vl_length_dh(old[v], new[v], old[topo.he_prev[m]], old[topo.he_next[m]],
                                    (stiff[mp], base[mp]), (stiff[m], base[m]), w1, w2,
                                    cw[topo.he_cell[m]])
    assert float(dh) == pytest.approx(LAM * expect, rel=1e-9, abs=1e-9)


def test_division_carries_cell_w_and_the_rule_reads_it():
    """Both daughters keep the parent's value (jaxleaf keeps every per-cell field; VirtualLeaf's
    new daughter would start at 1: Cell::DivideOverAxis makes it with ``new Cell()``). In the
    wall-element division rule, a copied element without its own stiffness takes its cell's
    wall stiffness (``WallElementInfo::stiffness``), the parent's or the neighbour's."""
    t = jl.random_tissue(9, 20)
    c = int(np.argmax(t.areas()))
    w = np.full(t.n_cells, 0.7)
    w[c] = 2.5
    t.cell["wall_stiffness"] = w.copy()
    t2 = t.copy()
    d = divide_cell(t2, c, L_T)
    assert d is not None
    got = t2.cell["wall_stiffness"]
    assert got.shape == (t.n_cells + 1,)
    assert got[c] == got[d.daughter] == 2.5
    np.testing.assert_array_equal(np.delete(got, [c, d.daughter]), 0.7)
    t3 = t.copy()
    d = divide_cell(t3, c, L_T, elastic_limit=1.15)
    assert d is not None
    owner = {}
    for ci, ring in enumerate(t3.cells):
        for a, b in zip(ring, ring[1:] + ring[:1]):
            owner[(a, b)] = ci
    vals = {}
    for k, (s, _) in t3.elements.items():
        if np.isfinite(s):
            vals.setdefault(owner[k] in (c, d.daughter), set()).add(s)
    assert vals[True] == {2.5}  # the parent's elements, copied by updateFrom
    assert vals.get(False, {0.7}) == {0.7}  # a neighbour's, if the cut crossed into one
    t3.validate()


def test_snapshot_round_trip_and_old_snapshots(tmp_path):
    t = jl.random_tissue(4, 12)
    _cell_w(t, seed=8)
    p = write_snapshot(tmp_path / "a.npz", t)
    t2 = read_snapshot(p)
    assert tissue_diff(t, t2) == []
    np.testing.assert_array_equal(t2.cell["wall_stiffness"], t.cell["wall_stiffness"])
    z = dict(np.load(p))
    del z["cell_wall_stiffness"]  # as written before the field existed
    np.savez(tmp_path / "old.npz", **z)
    np.testing.assert_array_equal(read_snapshot(tmp_path / "old.npz").cell["wall_stiffness"],
                                  np.ones(t.n_cells))


def test_version_1_snapshot_reads_with_cell_w_one():
    from helpers import DATA

    t = read_snapshot(DATA / "snapshot_v1.npz")
    assert "cell_wall_stiffness" not in np.load(DATA / "snapshot_v1.npz").files
    np.testing.assert_array_equal(t.cell["wall_stiffness"], np.ones(t.n_cells))
    np.testing.assert_array_equal(np.asarray(pack(t).data.wall_stiffness), 1.0)


def test_leafml_does_not_write_it(tmp_path):
    """VirtualLeaf2021 writes no wall stiffness (src/GUI/qtxmlwrite.cpp Cell::XMLAddCore) and
    reads none: a LeafML file loses it and reads back with 1."""
    t = jl.random_tissue(4, 12)
    _cell_w(t, seed=9)
    p = tmp_path / "a.xml"
    write_leafml(p, t)
    assert "wall_stiffness" not in p.read_text()
    np.testing.assert_array_equal(read_leafml(p).cell["wall_stiffness"], np.ones(t.n_cells))


def test_tissue_check_refuses_a_negative_or_non_finite_cell_w():
    t = jl.random_tissue(2, 8)
    t.cell["wall_stiffness"][1] = -0.5
    with pytest.raises(jl.TissueError, match=r"^cell 1: wall_stiffness must be >= 0, got -0.5$"):
        t.validate()
    t.cell["wall_stiffness"][1] = np.nan
    with pytest.raises(jl.TissueError, match=r"^cell 1: wall_stiffness is not finite$"):
        t.validate()


def test_a_models_host_hook_sets_it_on_the_device():
    """``after_housekeeping`` sets ``tissue.cell["wall_stiffness"]`` and returns True: the
    engine repacks and the device state carries the values (as Tutorial 1C's element
    stiffness)."""
    from jaxleaf.mechanics.simulate import Simulation

    t = jl.random_tissue(1, 6)
    seen = []

    def hook(tissue):
        seen.append(tissue.n_cells)
        tissue.cell["wall_stiffness"] = 1.0 + np.arange(tissue.n_cells, dtype=float)
        return True

    sim = Simulation(t, params=_params(T=1.0, mc_stepsize=0.4), mechanics=None, topology=None,
                     housekeeping=None, after_housekeeping=hook)
    np.testing.assert_array_equal(np.asarray(sim.state.data.wall_stiffness)[: t.n_cells], 1.0)
    sim.step()
    n = sim.tissue.n_cells
    np.testing.assert_array_equal(np.asarray(sim.state.data.wall_stiffness)[:n],
                                  1.0 + np.arange(n))
    assert seen == [n]
