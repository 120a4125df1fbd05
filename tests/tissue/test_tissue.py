"""Tissue construction, derived topology, validation, packing and capacity."""

import jax
import numpy as np
import pytest

import jaxleaf as jl
from jaxleaf.mechanics.geometry import cell_areas, cell_centroids, cell_lengths, wall_lengths
from jaxleaf.tissue.colouring import colouring_conflicts
from jaxleaf.tissue.packing import pack
from jaxleaf.tissue.tissue import TissueError, junction_nodes, long_axis, polygon_moments


def test_one_cell_start_matches_virtualleaf():
    t = jl.one_cell()
    t.validate()
    assert t.n_nodes == 10 and t.n_cells == 1
    p = t.pos[t.cells[0]]
    chord = np.linalg.norm(p[1] - p[0])
    assert chord / 2 == pytest.approx(3.09017, abs=1e-5)
    assert t.areas()[0] == pytest.approx(0.5 * 10 * 100 * np.sin(2 * np.pi / 10))


@pytest.mark.parametrize("make", [lambda: jl.rectangle(2, 1), lambda: jl.grid(3, 2, sub=2),
                                  lambda: jl.hex_tissue(4, 3), lambda: jl.random_tissue(3, 20)])
def test_constructors_validate(make):
    t = make()
    t.validate()
    topo = t.topology
    # Internal elements come in opposite pairs; margin elements chain into the outline.
    tw = topo.he_twin
    inner = tw >= 0
    assert np.all(topo.he_node[tw[inner]] == topo.he_next[inner])
    assert len(topo.outline) == int((~inner).sum())


def test_grid_walls_and_neighbours():
    t = jl.grid(3, 3)
    topo = t.topology
    internal = [k for k in topo.wall_keys if k[1] >= 0]
    margin = [k for k in topo.wall_keys if k[1] < 0]
    assert len(internal) == 12  # 3x3 grid: 2*3*2 shared walls
    assert len(margin) == 8  # every border cell has one margin wall
    assert t.node_fixed.sum() == 0


def test_validate_rejects_clockwise_cell():
    t = jl.grid(2, 1)
    t.cells[0] = t.cells[0][::-1]
    t.touch(edges=True)
    with pytest.raises(TissueError):
        t.validate()


def test_validate_rejects_self_intersection():
    t = jl.rectangle(2, 2, nx=2, ny=2)
    # Pull a node across the cell: bow-tie.
    t.pos[1] = [0.0, 3.0]
    with pytest.raises(TissueError, match="not a simple polygon|non-positive|outline"):
        t.validate()


def test_validate_rejects_overlap_and_bad_refs():
    t = jl.grid(2, 1)
    t.cells.append(list(t.cells[0]))
    t.cell = {k: np.append(v, v[0]) for k, v in t.cell.items()}
    t.chem = np.zeros((3, 0))
    t.touch(edges=True)
    with pytest.raises(TissueError, match="same direction"):
        t.validate()
    t = jl.grid(2, 1)
    t.cells[1] = t.cells[1][:-1] + [999]
    with pytest.raises(TissueError, match="outside"):
        t.validate()


def test_validate_rejects_nan():
    t = jl.grid(2, 2)
    t.pos[3, 0] = np.nan
    with pytest.raises(TissueError, match="node 3"):
        t.validate()


def test_colouring_has_no_conflicts():
    t = jl.random_tissue(5, 40)
    pack(t)
    assert (t.colour >= 0).all()
    assert colouring_conflicts(t) == []
    # Direct check: same-coloured nodes never share a cell.
    for ring in t.cells:
        assert len(set(t.colour[ring].tolist())) == len(ring)


def _dense_reference(t):
    out = []
    for p in t.polygons():
        a, c, m = polygon_moments(p)
        lam, _, _ = long_axis(*m)
        out.append((a, c, 4 * np.sqrt(lam / a)))
    return out


def test_masked_geometry_equals_dense_brute_force():
    t = jl.random_tissue(7, 30)
    s = pack(t, jl.Capacity(N=512, E=1024, C=128, W=512, G=32, S=64, Sc=128, P=2048, B=128, Sm=16))
    ref = _dense_reference(t)
    C = t.n_cells
    a = np.asarray(cell_areas(s))
    cen = np.asarray(cell_centroids(s))
    ln = np.asarray(cell_lengths(s))
    np.testing.assert_allclose(a[:C], [r[0] for r in ref], rtol=1e-12)
    np.testing.assert_allclose(cen[:C], [r[1] for r in ref], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ln[:C], [r[2] for r in ref], rtol=1e-10)
    assert np.all(a[C:] == 0) and np.all(ln[C:] == 0)
    # Wall lengths: each wall's elements summed once.
    wl = np.asarray(wall_lengths(s))[: len(t.topology.wall_keys)]
    topo = t.topology
    d = np.linalg.norm(t.pos[topo.he_next] - t.pos[topo.he_node], axis=1)
    brute = np.zeros(len(wl))
    for h in range(len(d)):
        if topo.he_side[h] == 0:
            brute[topo.he_wall[h]] += d[h]
    np.testing.assert_allclose(wl, brute, rtol=1e-12)


def test_long_axis_isotropic_and_gradient_finite():
    lam, vx, vy = long_axis(2.0, 0.0, 2.0)
    assert lam == 2.0 and (vx, vy) == (1.0, 0.0)
    f = lambda m: long_axis(m[0], m[1], m[2], xp=jax.numpy)[0]  # noqa: E731
    g = jax.grad(f)(jax.numpy.array([2.0, 0.0, 2.0]))
    assert np.all(np.isfinite(np.asarray(g)))
    lam, vx, vy = long_axis(3.0, 0.0, 1.0)
    assert lam == 3.0 and abs(vx) == 1.0
    # Elongated along y.
    _, vx, vy = long_axis(1.0, 0.0, 5.0)
    assert abs(vy) == pytest.approx(1.0)


def test_cell_length_of_ellipse_is_major_axis():
    th = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    p = np.stack([10 * np.cos(th), 3 * np.sin(th)], axis=1)
    a, _, m = polygon_moments(p)
    lam, _, _ = long_axis(*m)
    assert 4 * np.sqrt(lam / a) == pytest.approx(20.0, rel=1e-4)


def test_capacity_grows_by_powers_of_two_and_never_shrinks():
    t = jl.grid(2, 2)
    s = pack(t)
    cap = s.capacity
    assert all(v & (v - 1) == 0 for v in cap)
    big = jl.grid(12, 12)
    s2 = pack(big, cap)
    assert all(b >= a for a, b in zip(cap, s2.capacity))
    assert s2.capacity.C >= big.n_cells and s2.capacity.N >= big.n_nodes
    # Within capacity the shapes are unchanged.
    s3 = pack(jl.grid(2, 3), s2.capacity)
    assert s3.capacity == s2.capacity


def test_fixed_topology_is_packed_without_headroom():
    """A tissue that cannot divide or yield gets power-of-two capacities with no headroom
    (padding is pure cost there); a growing one keeps the headroom."""
    from jaxleaf.tissue.packing import MIN_CAPACITY, needed_capacity

    t = jl.grid(12, 12)  # 144 cells
    need = needed_capacity(t)
    tight = pack(t, headroom=1.0).capacity
    loose = pack(t).capacity
    for n, a, b, lo in zip(need, tight, loose, MIN_CAPACITY):
        assert a >= n and a & (a - 1) == 0
        assert a < 2 * max(n, lo)  # the smallest power of two that fits
        assert b >= a
    assert tight.C == 256 and loose.C == 256  # 144 cells: 1.5 x 144 still fits 256
    assert pack(t, headroom=2.0).capacity.C == 512
    with pytest.raises(ValueError, match="headroom"):
        pack(t, headroom=0.5)
    assert jl.Simulation(jl.grid(12, 12), topology=None).capacity == tight
    assert jl.Simulation(jl.grid(12, 12)).capacity == loose


def test_pack_to_numpy_equals_pack_to_device():
    """``pack(device=False)`` (BatchSimulation's repacks, copied into its batch on the host) gives
    numpy leaves with the same values, dtypes and capacity as the device state."""
    t = jl.grid(3, 2)
    t.cell["target_area"] = np.linspace(1.0, 2.0, t.n_cells)
    a, b = pack(t), pack(t, device=False)
    assert a.capacity == b.capacity
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) > 40 and all(isinstance(x, np.ndarray) for x in lb)
    for x, y in zip(la, lb):
        assert isinstance(x, jax.Array) and x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), y)


def test_wall_break_cuts_a_run_and_a_bad_one_is_one_line():
    t = jl.grid(2, 1, sub=3)
    before = t.topology
    inner = [n for n in t.cells[0] if n in t.cells[1] and not junction_nodes(before, t.n_nodes)[n]]
    assert len(inner) == 2  # the shared side has 3 elements: 2 nodes inside it
    t.wall_break[inner[0]] = True
    t.touch()
    after = t.topology
    assert [k for k in after.wall_keys if k[:2] == (0, 1)] == [(0, 1, 0), (0, 1, 1)]
    assert len(after.wall_keys) == len(before.wall_keys) + 1
    t.validate()
    t.wall_break = np.zeros(t.n_nodes - 1, bool)
    t.touch()
    with pytest.raises(TissueError, match=r"wall_break has shape \(\d+,\)"):
        t.validate()


def test_packed_state_keeps_walls_split_at_a_break():
    """pack/unpack_into: the device arrays have one row per wall, a wall split at a break
    included, and transporters come back to their own wall keys."""
    import equinox as eqx

    from jaxleaf.tissue.packing import unpack_into

    t = jl.grid(2, 1, sub=3)
    inner = [n for n in t.cells[0] if n in t.cells[1]
             and not junction_nodes(t.topology, t.n_nodes)[n]]
    t.wall_break[inner[0]] = True
    t.touch()
    t.wall_chem_names = ("pin",)
    keys = t.topology.wall_keys
    for i, k in enumerate(keys):
        t.wall_state[k] = np.array([[i], [100.0 + i]])
    s = pack(t)
    W = len(keys)
    assert int(np.asarray(s.graph.wall_mask).sum()) == W
    he_wall = np.asarray(s.graph.he_wall)[: len(t.topology.he_node)]
    assert np.array_equal(he_wall, t.topology.he_wall)
    a, b = keys.index((0, 1, 0)), keys.index((0, 1, 1))
    assert np.asarray(s.data.wall_chem)[a, 0, 0] == a and np.asarray(s.data.wall_chem)[b, 0, 0] == b
    s = eqx.tree_at(lambda s: s.data.wall_chem, s, s.data.wall_chem * 2)
    unpack_into(s.data, t)
    assert t.wall_state[(0, 1, 1)].tolist() == [[2.0 * b], [2.0 * (100.0 + b)]]
