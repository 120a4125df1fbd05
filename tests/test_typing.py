"""The jaxtyping shape annotations of the public functions and record types are checked at run
time here (jaxtyping's ``jaxtyped`` with beartype): the right shapes pass, a wrong one raises,
so the annotations cannot drift from the code (issue #18, item 4; ``jaxleaf.arrays`` names the
dimensions)."""

from __future__ import annotations

import dataclasses
import inspect
import typing

import jax
import jax.numpy as jnp
import pytest

beartype = pytest.importorskip("beartype").beartype
from beartype.door import is_bearable  # noqa: E402
from jaxtyping import TypeCheckError, jaxtyped  # noqa: E402

import jaxleaf as jl  # noqa: E402
from jaxleaf.chemistry import ode  # noqa: E402
from jaxleaf.chemistry.field import make_context  # noqa: E402
from jaxleaf.mechanics import batch_chemistry, geometry, metropolis  # noqa: E402
from jaxleaf.mechanics.energy import Hamiltonian, MechParams  # noqa: E402
from jaxleaf.mechanics.records import StepRecord  # noqa: E402
from jaxleaf.models import MODELS, AbstractModel, Diffusion, Venation  # noqa: E402


def checked(fn):
    """``fn`` under jaxtyping's checker with beartype (arguments and result)."""
    return jaxtyped(typechecker=beartype)(fn)


def field_errors(obj) -> list:
    """Fields of a NamedTuple / eqx.Module ``obj`` that do not match their annotations, the
    dimension names shared across the fields (one jaxtyping context)."""
    hints = typing.get_type_hints(type(obj))
    names = getattr(type(obj), "_fields", None) or [f.name for f in dataclasses.fields(obj)]
    bad = []
    with jaxtyped("context"):
        for name in names:
            hint = hints[name]
            if not is_bearable(getattr(obj, name), hint):
                bad.append(f"{type(obj).__name__}.{name}: {getattr(obj, name)!r:.80} is not {hint}")
    return bad


def trace(fn, *args, **static):
    """Trace ``checked(fn)(*args, **static)`` with ``jax.eval_shape`` (no compile, no run: the
    checks see tracers of the right shapes) and check the fields of the record types it returns.
    Returns ``(shapes of the result, field errors)``."""
    errors = []

    def run(*a):
        r = checked(fn)(*a, **static)
        parts = r if isinstance(r, tuple) and not hasattr(type(r), "_fields") else (r,)
        for x in parts:
            if hasattr(type(x), "_fields") or dataclasses.is_dataclass(x):
                errors.extend(field_errors(x))
        return r

    return jax.eval_shape(run, *args), errors


@pytest.fixture(scope="module")
def tissue_state():
    t = jl.hex_tissue(2, 2, radius=10.0)
    m = Venation()
    m.initial_conditions(t)
    return t, m, jl.pack(t)


def test_geometry_functions_take_and_give_their_annotated_shapes(tissue_state):
    _, _, s = tissue_state
    C, N = s.graph.cell_mask.shape[0], s.data.pos.shape[0]
    for name, shape in (("cell_areas", (C,)), ("cell_centroids", (C, 2)),
                        ("cell_lengths", (C,)), ("cell_perimeters", (C,)),
                        ("element_lengths", s.graph.he_mask.shape),
                        ("wall_lengths", s.graph.wall_mask.shape),
                        ("reference_points", (C, 2))):
        out, _ = trace(getattr(geometry, name), s, s.data.pos)
        assert out.shape == shape, name
    (lam, axes), _ = trace(geometry.cell_axes, s)
    assert lam.shape == (C,) and axes.shape == (C, 2)
    assert trace(geometry.cell_sums, s, moments=True)[1] == []
    with pytest.raises(TypeCheckError):  # positions must be (N, 2)
        trace(geometry.cell_areas, s, jnp.zeros((N, 3)))
    with pytest.raises(TypeCheckError):  # reference points (C, 2), not (C, 3)
        trace(geometry.cell_sums, s, s.data.pos, jnp.zeros((C, 3)))


def test_energy_and_relax_signatures(tissue_state):
    _, _, s = tissue_state
    ham, params = Hamiltonian.from_names(("area", "wall_springs")), MechParams()
    assert field_errors(params) == []
    e, _ = trace(Hamiltonian.energy, ham, s, params)
    assert e.shape == ()
    with pytest.raises(TypeCheckError):  # positions (N, 1)
        trace(Hamiltonian.energy, ham, s, params, s.data.pos[:, :1])
    relax = metropolis.relax.__wrapped__  # the function under jax.jit
    key = jax.random.PRNGKey(0)
    (s2, stats), errors = trace(relax, s, ham, params, key, 2, criterion="fixed")
    assert errors == [] and stats.sweeps.shape == () and s2.data.pos.shape == s.data.pos.shape
    with pytest.raises(TypeCheckError):  # max_sweeps is an int scalar, not (2,)
        trace(relax, s, ham, params, key, jnp.ones(2, jnp.int32), criterion="fixed")


def test_equilibrium_result_shapes(tissue_state):
    from jaxleaf.mechanics.equilibrium import EquilibriumSolver

    _, _, s = tissue_state
    solver = EquilibriumSolver.for_state(s, None)
    eq, errors = trace(EquilibriumSolver.__call__, solver, s, MechParams())
    assert errors == [] and eq.pos.shape == s.data.pos.shape


def test_chemistry_signatures_and_solution_shapes(tissue_state):
    _, m, s = tissue_state
    C, W = s.graph.cell_mask.shape[0], s.graph.wall_mask.shape[0]
    d = Diffusion()
    sol, errors = trace(ode.integrate, d, s, 1.0, chem=jnp.ones((C, 1)),
                        wall_chem=jnp.zeros((W, 2, 0)))
    assert errors == [] and sol.chem.shape == (C, 1)
    with pytest.raises(TypeCheckError):  # (C, n_chem), not (C,)
        trace(ode.integrate, d, s, 1.0, chem=jnp.ones(C))
    (dc, dw), _ = trace(ode.rates, m, s)
    assert dc.shape == s.data.chem.shape and dw.shape == s.data.wall_chem.shape
    with pytest.raises(TypeCheckError):  # a cell field of the wrong length
        trace(ode.rates, m, s, {"source": jnp.zeros(C + 1)})
    (c, w), _ = trace(ode.solve_chemistry, m, s, 0.5)
    assert c.shape == s.data.chem.shape and w.shape == s.data.wall_chem.shape
    bsol, errors = trace(batch_chemistry.integrate_batch, [d, Diffusion(D=(0.02,))], s, 0.5,
                         chem=jnp.ones((2, C, 1)), wall_chem=jnp.zeros((2, W, 2, 0)))
    assert bsol.chem.shape == (2, C, 1) and errors == []


def test_model_views_and_housekeeping_match_their_annotations(tissue_state):
    t, m, s = tissue_state
    C = s.graph.cell_mask.shape[0]
    base = jnp.asarray(t.base_area)

    def views(st):
        ctx = make_context(m, st, {})
        wc = jnp.minimum(st.graph.wall_cells, C - 1)
        rates = m.wall_dynamics(st.data.chem[wc[:, 0]], st.data.chem[wc[:, 1]], st.data.wall_chem,
                                ctx.wall)
        return ctx.cell, ctx.wall, rates

    assert trace(views, s)[1] == []
    areas = geometry.cell_areas(s)
    for name, cls in MODELS.items():
        _, errors = trace(cls.housekeeping, cls(), s, areas, base)
        assert errors == [], name
    # the check can fail: a float divide flag is not a Housekeeping
    bad = jl.Housekeeping(target_area=s.data.target_area, divide=jnp.zeros(C),
                          cell_type=s.data.cell_type)
    assert [e.split(":")[0] for e in field_errors(bad)] == ["Housekeeping.divide"]


def interface_errors(base, impl, *args) -> tuple:
    """Call ``impl(*args)`` and check the arguments and the result against the annotations of
    ``base`` (the abstract hook it implements), dimensions shared in one jaxtyping context."""
    hints = typing.get_type_hints(base)
    bound = inspect.signature(base).bind(*args)
    bad = []
    with jaxtyped("context"):
        for name, v in bound.arguments.items():
            if name in hints and not is_bearable(v, hints[name]):
                bad.append(f"argument {name}: {getattr(v, 'shape', v)} is not {hints[name]}")
        out = impl(*args)
        if not is_bearable(out, hints["return"]):
            bad.append(f"result: {getattr(out, 'shape', out)} is not {hints['return']}")
        if hasattr(type(out), "_fields"):
            bad += field_errors(out)
    return out, bad


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_models_device_hooks_keep_the_interface_shapes(name):
    cls = MODELS[name]
    model = cls()
    t = jl.hex_tissue(2, 2, radius=10.0)
    model.initial_conditions(t)
    s = jl.pack(t)
    C = s.graph.cell_mask.shape[0]
    fields = {f: jnp.zeros(C) for f in cls.cell_fields}
    errors = []

    def run(st):
        ctx = make_context(model, st, fields)
        wc = jnp.minimum(st.graph.wall_cells, C - 1)
        c1, c2, w = st.data.chem[wc[:, 0]], st.data.chem[wc[:, 1]], st.data.wall_chem
        for hook, args in (("cell_dynamics", (st.data.chem, ctx.cell)),
                           ("transport", (c1, c2, w, ctx.wall)),
                           ("boundary_flux", (c1, w, ctx.wall)),
                           ("wall_dynamics", (c1, c2, w, ctx.wall)),
                           ("housekeeping", (st, geometry.cell_areas(st),
                                             jnp.asarray(t.base_area)))):
            _, bad = interface_errors(getattr(AbstractModel, hook), getattr(cls, hook), model,
                                      *args)
            errors.extend(f"{hook} {b}" for b in bad)
        return None

    jax.eval_shape(run, s)
    assert errors == []


def test_the_interface_check_catches_a_hook_of_the_wrong_shape(tissue_state):
    _, m, s = tissue_state
    ctx = make_context(m, s, {})
    _, bad = interface_errors(AbstractModel.cell_dynamics, lambda self, c, cell: c[:, :1], m,
                              s.data.chem, ctx.cell)
    assert len(bad) == 1 and bad[0].startswith("result")


def test_step_records_are_typed_and_keep_their_keys():
    t = jl.one_cell()
    sim = jl.Simulation(t, mechanics=None, seed=1)  # no relaxation: nothing large to compile
    recs = sim.run(3)
    assert len(recs) == 3 and all(type(r) is StepRecord for r in recs)
    r = recs[-1]
    assert field_errors(r) == []
    assert r["cells"] == r.cells and r["step"] == 3 and r[0] == 3  # name or position
    assert list(r.as_dict()) == [f for f in StepRecord._fields if not f.startswith("ode_")]
    with pytest.raises(KeyError):
        r["no_such_field"]
    with pytest.raises(TypeError, match="unknown entries"):
        StepRecord.from_dict({**r.as_dict(), "extra": 1})
    with pytest.raises(KeyError, match="missing energy"):
        StepRecord.from_dict({k: v for k, v in r.as_dict().items() if k != "energy"})
    assert r.energy == 0.0 and r.sweeps == 0 and r.hit_cap is False
