"""One error module (issue #18): every exception class of jaxleaf is defined in ``jaxleaf.errors``,
which imports nothing from jaxleaf; each class is still importable from the module that defined
it before and from ``jaxleaf`` where it was exported, and keeps its builtin base."""

import ast
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import SRC

import jaxleaf
from jaxleaf import errors

#: ``{class: (its module before issue #18, its builtin base)}``.
OLD_HOMES = {
    "TissueError": ("jaxleaf.tissue.tissue", ValueError),
    "SimulationError": ("jaxleaf.mechanics.simulate", RuntimeError),
    "ChemistryError": ("jaxleaf.chemistry.errors", RuntimeError),
    "SceneError": ("jaxleaf.scene.schema", ValueError),
    "ResumeError": ("jaxleaf.scene.checkpoint", ValueError),
    "LeafMLError": ("jaxleaf.io._leafml_common", ValueError),
    "ConvertError": ("jaxleaf.io.convert", ValueError),
    "SnapshotError": ("jaxleaf.io.snapshot", ValueError),
    "FitError": ("jaxleaf.fitting.errors", ValueError),
    "ScreenError": ("jaxleaf.screening.spec", ValueError),
    "RenderInterrupted": ("jaxleaf.scene.drive", KeyboardInterrupt),
}
#: Further modules that re-export a class (names code imports from them today).
ALSO_FROM = {"ChemistryError": ["jaxleaf.chemistry.solver"], "LeafMLError": ["jaxleaf.io.leafml"],
             "SceneError": ["jaxleaf.scene.scene", "jaxleaf.scene.runner"],
             "ResumeError": ["jaxleaf.scene.runner"], "RenderInterrupted": ["jaxleaf.scene.runner"],
             "FitError": ["jaxleaf.fitting"]}
#: Exported from ``jaxleaf`` before issue #18 (``JaxleafError`` is new).
PUBLIC = ["TissueError", "SimulationError", "ChemistryError", "SceneError", "LeafMLError",
          "ConvertError", "SnapshotError", "FitError", "ScreenError"]


def _exception_classes(path: Path) -> list:
    """Names of the classes in ``path`` whose base names end like an exception's."""
    out = []
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.ClassDef):
            bases = [b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in n.bases]
            if any(b.endswith(("Error", "Exception", "Warning", "Interrupt")) for b in bases):
                out.append(n.name)
    return out


def test_every_exception_class_is_defined_in_errors_only():
    where = {p.relative_to(SRC).as_posix(): c for p in SRC.rglob("*.py")
             if (c := _exception_classes(p))}
    assert set(where) == {"errors.py"}, where
    assert set(where["errors.py"]) == set(OLD_HOMES) | {"JaxleafError"}
    assert set(errors.__all__) == set(where["errors.py"])


def test_errors_imports_nothing_from_jaxleaf():
    tree = ast.parse((SRC / "errors.py").read_text())
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            assert not n.level and not (n.module or "").startswith("jaxleaf"), ast.dump(n)
        elif isinstance(n, ast.Import):
            assert not any(a.name.startswith("jaxleaf") for a in n.names), ast.dump(n)


@pytest.mark.parametrize("name", sorted(OLD_HOMES))
def test_old_paths_and_bases_kept(name):
    home, builtin = OLD_HOMES[name]
    cls = getattr(errors, name)
    for mod in [home] + ALSO_FROM.get(name, []):
        assert getattr(importlib.import_module(mod), name) is cls, mod
    assert issubclass(cls, builtin)
    # a Ctrl-C during rendering must not be caught by `except JaxleafError`
    assert issubclass(cls, errors.JaxleafError) == (name != "RenderInterrupted")


def test_public_errors_and_base():
    for name in PUBLIC + ["JaxleafError"]:
        assert name in jaxleaf.__all__ and getattr(jaxleaf, name) is getattr(errors, name)
    assert issubclass(jaxleaf.ChemistryError, jaxleaf.SimulationError)
    with pytest.raises(jaxleaf.JaxleafError, match=r"^f\.toml: run\.steps: must be > 0$"):
        raise jaxleaf.SceneError("f.toml", "run.steps", "must be > 0")
    with pytest.raises(ValueError, match=r"^a\.toml: b: c$"):
        raise jaxleaf.FitError("c", "b").located("a.toml")


def test_error_classes_load_no_diffrax():
    """``jaxleaf.ChemistryError``/``FitError``/``ScreenError`` come from jaxleaf.errors, so naming
    one (``except jl.FitError``) loads neither diffrax nor the fitting layer."""
    code = ("import sys, jaxleaf as jl; jl.ChemistryError, jl.FitError, jl.ScreenError; "
            "print(sorted(m for m in sys.modules if m == 'diffrax' "
            "or m.startswith(('jaxleaf.chemistry', 'jaxleaf.fitting', 'jaxleaf.screening'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, JAXLEAF_CACHE_DIR=""), cwd=SRC.parents[1],
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
