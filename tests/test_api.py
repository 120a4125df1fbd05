"""The public API (issue #18, item 3): every exported name resolves and is listed by ``dir``; the
notebooks and README code import no private name; float64 is switched on by an explicit
``jaxleaf.enable_x64()`` (importing jaxleaf leaves JAX alone) and missing float64 is one clear
error; diffrax solver and adjoint objects are accepted beside the file's strings."""

import ast
import json
import os
import re
import subprocess
import sys
import textwrap

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import REPO

import jaxleaf
import jaxleaf.models


def _code_blocks():
    """``{where: python source}`` of every notebook code cell and README python block (IPython
    magics dropped)."""
    out = {}
    for nb in sorted((REPO / "notebooks").glob("*.ipynb")):
        for i, c in enumerate(json.loads(nb.read_text())["cells"]):
            if c["cell_type"] == "code":
                src = "".join(c["source"])
                out[f"{nb.name} cell {i}"] = "\n".join(
                    ln for ln in src.splitlines() if not ln.lstrip().startswith(("%", "!")))
    readme = (REPO / "README.md").read_text()
    for k, m in enumerate(re.finditer(r"^( *)```python\n(.*?)^\1```", readme, re.S | re.M)):
        out[f"README python block {k}"] = textwrap.dedent(m.group(2))
    return out


def test_every_public_name_resolves_and_is_listed():
    assert "enable_x64" in jaxleaf.__all__ and "ConstantGrowth" in jaxleaf.__all__
    for mod in (jaxleaf, jaxleaf.models):
        assert len(set(mod.__all__)) == len(mod.__all__)
        assert not [n for n in mod.__all__ if n.startswith("_")]
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, f"{mod.__name__}: {missing}"
    # dir() lists the lazy names too (they are not module globals until first use)
    assert set(jaxleaf.__all__) <= set(dir(jaxleaf))
    assert set(jaxleaf._LAZY) <= set(dir(jaxleaf))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        jaxleaf.nope  # noqa: B018


def test_docs_use_only_public_names():
    """No notebook cell or README python block imports a private module (``jaxleaf._x``,
    ``jaxleaf.models._x``) or touches one as an attribute, every ``jaxleaf`` name they use is
    exported, and each one that imports jaxleaf switches float64 on."""
    blocks = _code_blocks()
    assert len([b for b in blocks if b.startswith("README")]) >= 3
    private, unknown = [], []
    for where, src in blocks.items():
        tree = ast.parse(src, where)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxleaf"):
                mod = node.module
                if any(p.startswith("_") for p in mod.split(".")):
                    private.append((where, mod))
                    continue
                target = jaxleaf.models if mod == "jaxleaf.models" else jaxleaf
                unknown += [(where, f"{mod}.{a.name}") for a in node.names
                            if a.name not in target.__all__]
            elif isinstance(node, ast.Import):
                private += [(where, a.name) for a in node.names if a.name.startswith("jaxleaf")
                            and any(p.startswith("_") for p in a.name.split("."))]
            elif (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                  and node.value.id in ("jaxleaf", "jl")):
                if node.attr.startswith("_") or node.attr not in jaxleaf.__all__:
                    unknown.append((where, f"{node.value.id}.{node.attr}"))
    assert not private, private
    assert not unknown, unknown
    # a notebook as a whole, a README block on its own, switches float64 on where it imports
    units = {}
    for where, src in blocks.items():
        units.setdefault(where.split(" cell ")[0], []).append(src)
    for unit, srcs in units.items():
        src = "\n".join(srcs)
        if re.search(r"^\s*(import|from) jaxleaf", src, re.M):
            assert "enable_x64()" in src, f"{unit} imports jaxleaf without enable_x64()"


_X64 = r"""
import sys
from pathlib import Path
import jax
import jaxleaf as jl
print("X64_AT_IMPORT", jax.config.jax_enable_x64)
errors = []
def expect(f):
    try:
        f()
    except jl.SimulationError as e:
        errors.append(str(e))
    else:
        errors.append("NO ERROR")
out = Path(sys.argv[1]) / "run"
expect(lambda: jl.Simulation(jl.hex_tissue(2, 2)))
expect(lambda: jl.run(jl.load_scene(sys.argv[2]), out=out, progress=False))
expect(lambda: jl.pack(jl.hex_tissue(2, 2)))
# a float32 scene builds its float32 state without x64
sim32 = jl.load_scene(sys.argv[2], run__dtype="float32").simulation()
print("F32", sim32.state.data.pos.dtype)
expect(lambda: jl.equilibrium(jl.pack(jl.hex_tissue(2, 2), dtype="float32"), jl.MechParams()))
expect(lambda: jl.fit(None, None, None, []))
print("OUT_EXISTS", out.exists())
jl.enable_x64()
print("X64_AFTER", jax.config.jax_enable_x64)
print("F64", jl.Simulation(jl.hex_tissue(2, 2)).state.data.pos.dtype)
print("ERRORS" + "\x1e".join(errors))
"""


def test_x64_explicit_and_missing_x64_is_one_clear_error(tmp_path):
    """In a fresh process: ``import jaxleaf`` leaves ``jax_enable_x64`` off; a float64
    Simulation, scene run, pack, equilibrium and fit each raise :class:`SimulationError` with
    one line naming ``jaxleaf.enable_x64()`` (the run writes no directory); a float32 scene
    still builds; after ``jaxleaf.enable_x64()`` states are float64."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    env.update(JAXLEAF_CACHE_DIR="", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _X64, str(tmp_path),
                        str(REPO / "configs" / "demo.toml")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout
    assert "X64_AT_IMPORT False" in out
    assert "F32 float32" in out and "X64_AFTER True" in out and "F64 float64" in out
    assert "OUT_EXISTS False" in out
    errors = out.split("ERRORS", 1)[1].strip().split("\x1e")
    assert len(errors) == 5
    for e in errors:
        assert "\n" not in e and "needs 64-bit floats" in e and "jaxleaf.enable_x64()" in e, e
    assert "demo.toml (run.dtype = \"float64\")" in errors[1]


# ---------------------------------------------------------------------- diffrax objects
@pytest.fixture(scope="module")
def small():
    t = jaxleaf.hex_tissue(2, 2, radius=10.0)
    model = jaxleaf.models.Morphogen(D=(2.0,), aux_breakdown=0.05, leaf_tip_source=1.0)
    model.initial_conditions(t)
    return t, model


def test_diffrax_solver_object_same_as_name(small):
    """``solver=diffrax.Tsit5()`` gives exactly the solve of ``solver="tsit5"`` (integrate and
    Chemistry); a stiff solver object with its own options is used as given; anything else is
    one clear line."""
    t, model = small
    state = jaxleaf.pack(t, headroom=1.0)
    chem = jaxleaf.Chemistry(model)
    chem.bind(t)
    fields = chem.fields(t, state.graph.cell_mask.shape[0])
    by_name = jaxleaf.integrate(model, state, 20.0, fields=fields, solver="tsit5")
    by_obj = jaxleaf.integrate(model, state, 20.0, fields=fields, solver=diffrax.Tsit5())
    assert bool(by_name.ok) and bool(by_obj.ok)
    assert float(jnp.max(by_name.chem)) > 0.1  # something happened
    np.testing.assert_array_equal(np.asarray(by_obj.chem), np.asarray(by_name.chem))
    assert int(by_obj.num_steps) == int(by_name.num_steps)
    assert jaxleaf.Chemistry(model, solver=diffrax.Tsit5()).cfg.solver == diffrax.Tsit5()
    with pytest.raises(ValueError, match="solver must be a name .* or a diffrax.AbstractSolver"):
        jaxleaf.Chemistry(model, solver=3)
    with pytest.raises(ValueError, match="unknown solver 'tsit6'"):
        jaxleaf.Chemistry(model, solver="tsit6")


def test_diffrax_adjoint_object_is_the_one_used(small):
    """``fit``'s ``adjoint`` takes a ``diffrax.AbstractAdjoint`` and its solve uses that very
    object: ``diffrax.ForwardMode()`` (no reverse mode, which no name selects) makes the
    reverse-mode gradient fail where the default adjoint gives one (tests/fitting/test_fit.py checks
    those gradients against central differences); a bad adjoint is one FitError line. (A
    compiled gradient comparison would take ~15 s here.)"""
    from jaxleaf.fitting.data import _device_targets
    from jaxleaf.fitting.params import _starts, get_values
    from jaxleaf.fitting.problem import _value_and_grad, setup

    t, model = small
    C = t.n_cells
    data = {"time": np.full(C, 10.0), "cell": np.arange(C), "value": np.ones(C),
            "chemical": np.array([model.cell_chemicals[0]] * C)}
    fwd = diffrax.ForwardMode()
    problem, tg = setup(model, t, data, ["D", "aux_breakdown"], adjoint=fwd)
    assert problem.adjoint is fwd
    u = jnp.asarray(_starts(problem.specs, get_values(problem.model, problem.specs)))
    with pytest.raises(ValueError, match="Reverse-mode differentiation does not work"):
        _value_and_grad(u, _device_targets(tg), problem)
    with pytest.raises(jaxleaf.FitError, match="unknown adjoint 'backsolve'.*AbstractAdjoint"):
        jaxleaf.fit(model, t, data, ["D"], adjoint="backsolve")
