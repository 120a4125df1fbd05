"""The polished equilibrium (jaxleaf.mechanics.equilibrium) and its implicit gradients (issue #20).

References: the equilibrium is a minimum of the same Hamiltonian the Metropolis kernel samples
(gradient below tolerance, no higher than its Metropolis-relaxed start, T = 0 Metropolis finds
no downhill move from it), and its gradients equal central finite differences of re-polished
tissues (float64) for every kind of mechanical parameter.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxleaf as jl
from jaxleaf.mechanics import shape as _shape
from jaxleaf.mechanics.equilibrium import EquilibriumSolver, admissible, max_downhill_move

ALL = ("area", "wall_springs", "cell_length")
GTOL = 1e-10  # largest gradient component at the polished minimum (energy / length)
FD_REL = 1e-5  # required agreement with central differences


def _tissue(seed=3, fixed=()):
    t = jl.random_tissue(seed, 30)  # 36 cells
    t.cell["lambda_length"] = np.full(t.n_cells, 2.0)
    t.cell["target_length"] = np.sqrt(t.areas()) * 1.3
    for v in fixed:
        t.node_fixed[v] = True
    return t


def _relaxed(t, ham, p, headroom=1.5):
    s = jl.pack(t, headroom=headroom)
    s, _ = jl.relax(s, ham, p, jax.random.PRNGKey(0), 2000)
    return s


@pytest.fixture(scope="module")
def setup():
    ham = jl.Hamiltonian.from_names(ALL)
    p = jl.MechParams(lambda_length=100.0, T=1.0)
    t = _tissue()
    s = _relaxed(t, ham, p)  # headroom 1.5: padded nodes, elements, cells and walls
    assert s.data.pos.shape[0] > t.n_nodes and s.graph.cell_mask.shape[0] > t.n_cells
    solver = EquilibriumSolver.for_state(s, ham, gtol=GTOL)
    return dict(ham=ham, p=p, t=t, s=s, solver=solver, fwd=eqx.filter_jit(solver))


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_polish_is_a_minimum_below_the_metropolis_start(setup):
    """Converged (largest gradient component <= GTOL), lower in energy than the Metropolis-
    relaxed start, every cell still simple, and 20 T = 0 Metropolis sweeps from it (proposals of
    0.4, VirtualLeaf's step, and of 1e-3) accept no move at all."""
    s, p, ham = setup["s"], setup["p"], setup["ham"]
    eq = setup["fwd"](s, p)
    assert bool(eq.admissible) and bool(eq.converged)
    assert float(eq.grad_norm) <= GTOL
    assert float(eq.energy) < float(eq.energy_start)
    e_direct = float(ham.energy(s, p, eq.pos))
    np.testing.assert_allclose(e_direct, float(eq.energy), rtol=1e-12)
    assert bool(admissible(s, setup["solver"].tables, eq.pos))
    for step in (None, 1e-3):
        dh, acc = max_downhill_move(s, p, ham, eq.pos, jax.random.PRNGKey(5), 20, step)
        assert acc == 0 and dh == 0.0
    # the Metropolis-relaxed start itself is not a minimum: T = 0 sweeps still go downhill
    dh, acc = max_downhill_move(s, p, ham, s.data.pos, jax.random.PRNGKey(5), 20)
    assert acc > 0 and dh < 0


@pytest.mark.slow  # a second capacity compiles the polish again (~20 s)
def test_padding_does_not_change_the_equilibrium(setup):
    """The same start packed without headroom polishes to the same positions and energy."""
    s, p, ham, t = setup["s"], setup["p"], setup["ham"], setup["t"].copy()
    jl.unpack_into(s.data, t)
    s1 = jl.pack(t, headroom=1.0)
    assert s1.data.pos.shape[0] < s.data.pos.shape[0]
    e1 = EquilibriumSolver.for_state(s1, ham, gtol=GTOL)(s1, p)
    e2 = setup["fwd"](s, p)
    n = t.n_nodes
    np.testing.assert_allclose(np.asarray(e1.pos)[:n], np.asarray(e2.pos)[:n], atol=1e-9)
    np.testing.assert_allclose(float(e1.energy), float(e2.energy), rtol=1e-12)
    assert np.all(np.asarray(e2.pos)[n:] == np.asarray(s.data.pos)[n:])  # padding untouched


def _observable_loss(s, rng):
    """A random linear combination of every shape observable (and node positions)."""
    C, N = s.graph.cell_mask.shape[0], s.data.pos.shape[0]
    w = {k: jnp.asarray(rng.normal(size=C)) for k in _shape.CELL_OBSERVABLES}
    wc = np.asarray(s.graph.wall_cells)
    C = s.graph.cell_mask.shape[0]
    live = np.nonzero(np.asarray(s.graph.wall_mask) & (wc < C).all(1))[0][:6]
    pairs = wc[live]
    idx = _shape.wall_index(s, pairs)
    ww = jnp.asarray(rng.normal(size=len(pairs)))
    wn = jnp.asarray(rng.normal(size=(N, 2)))

    def loss(pos):
        tot = sum(jnp.sum(w[k] * f(s, pos)) for k, f in _shape.CELL_OBSERVABLES.items())
        tot += jnp.sum(ww * _shape.pair_wall_lengths(s, pos, idx, len(pairs)))
        return tot + 0.1 * jnp.sum(wn * _shape.node_positions(s, pos))

    return loss


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_gradients_match_central_differences_of_repolished_tissues(setup):
    """d loss(x*(theta)) / d theta by the implicit adjoint (reverse mode) against central
    differences (h = 1e-4 relative) of tissues re-polished from the equilibrium, for each
    parameter kind: lambda_length, rel_perimeter_stiffness, edge_rest_length, lambda_area, and a
    cell's target area, cell-length weight and target length; padding present, no fixed node
    (the rigid gauge)."""
    s0, p, solver = setup["s"], setup["p"], setup["solver"]
    s = eqx.tree_at(lambda q: q.data.pos, s0, setup["fwd"](s0, p).pos)  # polished start
    loss = _observable_loss(s, np.random.default_rng(0))

    def f(p, cells):
        st = eqx.tree_at(lambda q: (q.data.target_area, q.data.lambda_length,
                                    q.data.target_length), s, cells)
        return loss(solver(st, p).pos)

    cells = (s.data.target_area, s.data.lambda_length, s.data.target_length)
    gp, gc = eqx.filter_jit(jax.grad(f, argnums=(0, 1)))(p, cells)
    fwd, loss_j = setup["fwd"], jax.jit(loss)

    def f(p, cells):  # noqa: F811  the differences: the fixture's compiled polish, then the loss
        st = eqx.tree_at(lambda q: (q.data.target_area, q.data.lambda_length,
                                    q.data.target_length), s, cells)
        return loss_j(fwd(st, p).pos)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves((gp, gc)))
    for name in ("lambda_length", "rel_perimeter_stiffness", "edge_rest_length", "lambda_area"):
        v = float(getattr(p, name))
        h = 1e-4 * v

        def at(x, name=name):
            return float(f(eqx.tree_at(lambda q: getattr(q, name), p, jnp.asarray(x)), cells))

        fd = (at(v + h) - at(v - h)) / (2 * h)
        an = float(getattr(gp, name))
        assert abs(an - fd) <= FD_REL * abs(fd), (name, an, fd)
    for k, label in enumerate(("target_area", "lambda_length (cell)", "target_length")):
        for c in (0, 7):
            arr = cells[k]
            h = 1e-4 * float(arr[c])

            def at(x, k=k, c=c):
                cc = list(cells)
                cc[k] = cells[k].at[c].set(x)
                return float(f(p, tuple(cc)))

            fd = (at(float(arr[c]) + h) - at(float(arr[c]) - h)) / (2 * h)
            an = float(gc[k][c])
            assert abs(an - fd) <= FD_REL * abs(fd), (label, c, an, fd)
    # padded cells do not enter H: their gradient is exactly 0
    n = setup["t"].n_cells
    assert all(np.all(np.asarray(g)[n:] == 0) for g in gc)


@pytest.mark.slow
def test_fixed_nodes_forward_mode_and_node_positions():
    """With two fixed nodes (no gauge) and with one (rotation gauge): forward-mode (jacfwd)
    derivatives of node positions equal reverse mode and central differences."""
    ham = jl.Hamiltonian.from_names(("area", "wall_springs"))
    p = jl.MechParams(lambda_length=100.0, T=1.0)
    for fixed in ((0, 5), (0,)):
        t = _tissue(4, fixed)
        s0 = _relaxed(t, ham, p)
        solver = EquilibriumSolver.for_state(s0, ham, gtol=GTOL)
        assert solver.gauge == ("none" if len(fixed) == 2 else "rotation")
        s = eqx.tree_at(lambda q: q.data.pos, s0, eqx.filter_jit(solver)(s0, p).pos)
        wn = jnp.asarray(np.random.default_rng(1).normal(size=s.data.pos.shape))

        @eqx.filter_jit
        def f(lam):
            pp = eqx.tree_at(lambda q: q.lambda_length, p, lam)
            return jnp.sum(wn * _shape.node_positions(s, solver(s, pp).pos))

        lam = jnp.asarray(100.0)
        g_rev = float(eqx.filter_jit(jax.grad(f))(lam))
        g_fwd = float(eqx.filter_jit(jax.jacfwd(f))(lam))
        h = 1e-2
        fd = (float(f(lam + h)) - float(f(lam - h))) / (2 * h)
        assert abs(g_rev - fd) <= FD_REL * abs(fd), (fixed, g_rev, fd)
        assert abs(g_fwd - g_rev) <= 1e-8 * abs(g_rev)


def test_collinear_elements_are_not_crossings():
    """Yielding puts nodes on straight walls: two disjoint collinear elements of one cell are
    admissible (the plain sign test reads their round-off as a crossing), a proper crossing is
    not."""
    from jaxleaf.mechanics.equilibrium import _crosses_strict

    a, b = jnp.array([-17.99307075, -135.52277807]), jnp.array([6.18613965, -139.62013165])
    third = a + (b - a) / 3  # the grown tissue's cell 72 had such a ring
    two = a + 2 * (b - a) / 3
    assert not bool(_crosses_strict(b, two, third, a))
    assert bool(_crosses_strict(jnp.array([0.0, 0.0]), jnp.array([1.0, 1.0]),
                                jnp.array([0.0, 1.0]), jnp.array([1.0, 0.0])))
