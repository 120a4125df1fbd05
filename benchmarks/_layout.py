"""Run a benchmark on an engine from before the layer subpackages (``--src`` of an older checkout,
for side-by-side baselines): :func:`install` makes the new module paths (``jaxleaf.tissue.packing``,
``jaxleaf.mechanics.simulate``, ...) import the old flat modules. Nothing happens on an engine that
has the subpackages."""

import importlib
import importlib.abc
import importlib.util
import sys

#: new module path -> the flat module it was before the layer subpackages
OLD = {
    "tissue.tissue": "_tissue", "tissue.construct": "_construct", "tissue.validate": "_validate",
    "tissue.packing": "_state", "tissue.colouring": "_colouring",
    "mechanics.geometry": "_geometry", "mechanics.energy": "_energy",
    "mechanics.metropolis": "_metropolis", "mechanics.topology": "_topology",
    "mechanics.growth": "_growth", "mechanics.loop": "_loop",
    "mechanics.export_cache": "_export_cache", "mechanics.simulate": "_simulate",
    "mechanics.batch": "_batch", "mechanics.equilibrium": "_equilibrium",
    "mechanics.shape": "_shape", "chemistry.solver": "_chemistry",
    "io.snapshot": "_snapshot", "io.leafml": "_leafml", "io.export": "_export",
    "io.render": "_render", "io.stats": "_stats", "io.view": "_view", "io.atomic": "_atomic",
    "io.convert": "_leafml_cli", "scene.scene": "_scene", "scene.runner": "_runner",
    "cli.main": "_cli", "precision": "_precision",
}
_PKGS = {"jaxleaf." + k.rpartition(".")[0] for k in OLD if "." in k}
_MODS = {"jaxleaf." + k: "jaxleaf." + v for k, v in OLD.items()}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):
        if name in _PKGS:
            return importlib.util.spec_from_loader(name, self, is_package=True)
        if name in _MODS:
            return importlib.util.spec_from_loader(name, self)
        return None

    def create_module(self, spec):
        return importlib.import_module(_MODS[spec.name]) if spec.name in _MODS else None

    def exec_module(self, module):
        pass


def install() -> None:
    """Alias the new module paths to the flat modules when the jaxleaf on ``sys.path`` has no
    layer subpackages (call before importing them)."""
    if importlib.util.find_spec("jaxleaf.mechanics") is None and not any(
            isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())


#: ``python -c`` code that runs the jaxleaf command line on either layout (child processes)
CLI_MAIN = ("import sys, importlib.util as u; m = __import__('jaxleaf.cli.main' if "
            "u.find_spec('jaxleaf.cli') else 'jaxleaf._cli', fromlist=['main']); "
            "sys.exit(m.main(sys.argv[1:]))")
