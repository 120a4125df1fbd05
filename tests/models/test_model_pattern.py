"""Models follow equinox's abstract/final pattern (https://docs.kidger.site/equinox/pattern):
every ``eqx.Module`` class of jaxleaf is abstract or final, only abstract methods (and the
documented hooks of :class:`jaxleaf.models.AbstractModel`) are implemented by subclasses, every
final class declares all its fields, and switches are static fields (issue #18, item 4)."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS

import jaxleaf
from jaxleaf.models import MODELS, AbstractModel, AuxinGrowth, PinModel, Venation, param, switch
from jaxleaf.models._base import switch_fields

_ALLOWED = set(AbstractModel.HOOKS) | set(AbstractModel.DECLARATIONS)


def _jaxleaf_modules() -> list:
    """Every ``eqx.Module`` subclass defined in the jaxleaf package (all submodules imported)."""
    for info in pkgutil.walk_packages(jaxleaf.__path__, "jaxleaf."):
        if not info.name.endswith("__main__"):  # a module that runs a CLI on import
            importlib.import_module(info.name)
    out, todo = [], [eqx.Module]
    while todo:
        for c in todo.pop().__subclasses__():
            todo.append(c)
            if c.__module__.startswith("jaxleaf.") and c not in out:
                out.append(c)
    return out


def _is_abstract(cls) -> bool:
    return eqx._module._module.is_abstract_module(cls)


def _defined(cls, name):
    """The attribute ``name`` as written in ``cls``'s own body (``None`` if not there)."""
    return cls.__dict__.get(name)


def pattern_violations(classes) -> list:
    """Reasons the ``classes`` break the pattern (empty: they follow it)."""
    bad = []
    for cls in classes:
        subs = [c for c in classes if c is not cls and issubclass(c, cls)]
        if subs and not _is_abstract(cls):
            bad.append(f"{cls.__qualname__} is concrete but subclassed by "
                       f"{', '.join(c.__qualname__ for c in subs)}")
        bases = [b for b in cls.__mro__[1:] if b not in (object, eqx.Module)
                 and issubclass(b, eqx.Module)]
        for name, val in vars(cls).items():
            if name.startswith("__") or name in ("_abc_impl",):
                continue
            for b in bases:
                prev = _defined(b, name)
                if prev is None:
                    continue
                if getattr(prev, "__isabstractmethod__", False):
                    continue  # implementing an abstract method
                if b is AbstractModel and name in _ALLOWED:
                    continue  # a documented hook or declaration of AbstractModel
                bad.append(f"{cls.__qualname__}.{name} overrides the concrete "
                           f"{b.__qualname__}.{name}")
        if not _is_abstract(cls):
            own = list(vars(cls).get("__annotations__", {}))
            names = [f.name for f in dataclasses.fields(cls)]
            for n in names:
                if n not in own:
                    bad.append(f"{cls.__qualname__}: field {n!r} is declared in a base "
                               "class, not in the final class")
            if names != [n for n in own if n in names]:  # e.g. a base declared it as a field
                bad.append(f"{cls.__qualname__}: fields in the order {names}, not as written")
    return bad


def test_every_jaxleaf_module_is_abstract_or_final_without_overrides():
    classes = _jaxleaf_modules()
    assert {AbstractModel, PinModel, *MODELS.values()} <= set(classes)
    assert pattern_violations(classes) == []


def test_pattern_check_catches_a_concrete_parent_an_override_and_a_split_field():
    class Parent(AbstractModel):
        name = "parent"
        a: jnp.ndarray = param(1.0)

        def helper(self):
            return 1

    class Child(Parent):
        name = "child"
        b: jnp.ndarray = param(2.0)

        def helper(self):
            return 2

    bad = pattern_violations([AbstractModel, Parent, Child])
    assert any("Parent is concrete but subclassed" in b for b in bad)
    assert any("Child.helper overrides the concrete" in b for b in bad)
    assert any("Child.name overrides" in b for b in bad)
    assert any("field 'a' is declared in a base" in b for b in bad)


def test_registered_models_are_final_and_abstract_bases_cannot_be_built():
    for cls in MODELS.values():
        assert not _is_abstract(cls), cls
        cls()  # every model builds with its defaults
    for cls in (AbstractModel, PinModel):
        with pytest.raises(TypeError, match="abstract"):
            cls()
    # PinModel names the parameters its rules read (eqx.AbstractVar); the final class holds them
    assert dataclasses.fields(PinModel) == () and "k1" in PinModel.__abstractvars__


def test_every_model_has_every_hook_so_the_engine_needs_no_hasattr():
    for cls in MODELS.values():
        for h in AbstractModel.HOOKS:
            assert callable(getattr(cls, h)), (cls, h)
    # a model without a division rule: the default on_divide does nothing to the tissue
    from jaxleaf import hex_tissue

    t = hex_tissue(2, 2, radius=10.0)
    m = MODELS["diffusion"]()
    m.initial_conditions(t)
    before = t.chem.copy()
    assert m.on_divide(t, []) is None
    np.testing.assert_array_equal(t.chem, before)


def test_switches_are_static_fields_not_leaves():
    switched = {n: switch_fields(c) for n, c in MODELS.items() if switch_fields(c)}
    assert switched == {"auxin_growth": {"division_reset": (0, 1, 2)},
                        "venation": {"reset_membrane_pin": (0, 1), "outside_sink": (0, 1)},
                        "tutorial3": {"outside_sink": (0, 1)},
                        "infection": {"outside_sink": (0, 1)}}
    for name, sw in switched.items():
        cls = MODELS[name]
        m = cls()
        static = {f.name for f in dataclasses.fields(cls) if f.metadata.get("static")}
        assert set(sw) == static
        n_fields = len(dataclasses.fields(cls))
        assert len(jax.tree.leaves(m)) == n_fields - len(sw)  # switches are not leaves
        for k in sw:
            assert type(getattr(m, k)) is int
    # a switch is part of the structure: two values, two programs
    assert jax.tree.structure(Venation(outside_sink=1)) != jax.tree.structure(Venation())
    # TOML gives 2 or 2.0; anything else is refused with the name, not rounded
    assert AuxinGrowth.from_params({"division_reset": 2.0}).division_reset == 2
    with pytest.raises(ValueError, match="'division_reset' of model 'auxin_growth' is a "
                                         "switch: allowed 0, 1, 2, got 1.5"):
        AuxinGrowth.from_params({"division_reset": 1.5})
    with pytest.raises(ValueError, match="one of 0, 1"):
        Venation(reset_membrane_pin=0.5)


def test_a_fit_cannot_name_a_switch():
    from jaxleaf.fitting.errors import FitError
    from jaxleaf.fitting.params import param_specs

    with pytest.raises(FitError, match="'division_reset' of model 'auxin_growth' is a switch"):
        param_specs(AuxinGrowth(), ["division_reset"])
    assert [s.field for s in param_specs(AuxinGrowth(), ["transport"])] == ["transport_rate"]


def test_screen_members_that_differ_in_a_switch_run_in_different_batches():
    from jaxleaf.screening.spec import MODEL_SWITCH_KEYS

    assert {"model.division_reset", "model.reset_membrane_pin",
            "model.outside_sink"} == set(MODEL_SWITCH_KEYS)


def test_switch_helper_rejects_a_bad_allowed_value_at_build_time():
    class Sw(AbstractModel):
        name = "sw"
        mode: int = switch(1, (1, 3))

    assert Sw().mode == 1 and Sw(mode=3.0).mode == 3
    with pytest.raises(ValueError, match="one of 1, 3"):
        Sw(mode=2)
    assert inspect.isclass(Sw)


def test_a_scene_with_a_bad_switch_value_is_refused_naming_the_key(tmp_path):

    from jaxleaf.errors import SceneError

    cfg = CONFIGS
    text = (cfg / "fig5_auxin_growth.toml").read_text()
    assert "\ndivision_reset = 2.0" in text
    text = text.replace("\ndivision_reset = 2.0", "\ndivision_reset = 1.5")
    text = text.replace('leafml = "leaves/', f'leafml = "{cfg}/leaves/')
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(SceneError, match="model.division_reset: parameter 'division_reset' of "
                                         "model 'auxin_growth' is a switch: allowed 0, 1, 2, "
                                         "got 1.5"):
        jaxleaf.load_scene(tmp_path / "bad.toml")

