"""The scene key ``mechanics.compatibility_level``: VirtualLeaf2021's level (src/GUI/mesh.h
``WALL_STIFFNESS_HAMILTONIAN`` = bit 1; ``WALL_SLIDING`` mask 3) or ``"file"`` (the
``tissue.leafml`` file's ``<par>``, default 0xFFFF: src/Library/parameter.cpp
``Parameter::Parameter``) decides the wall-spring term.

What is tested: the mapping (0, 65535, levels without the bit, ``"file"`` on files with and
without the par), the sliding warning (once, naming the file), conflicts and bad values refused
with one line (exit 2 from the CLI), the resolved scene re-loading to the same terms, the
VirtualLeaf defaults of the wall-element term, and that a scene without the key is unchanged.
"""

import tomllib
import warnings

import pytest
from helpers import CONFIGS

from jaxleaf.cli import main as _cli
from jaxleaf.io.leafml import read_leafml, write_leafml
from jaxleaf.scene.scene import DEFAULT_EFFECTS, SceneError, load_scene

LEAVES = CONFIGS / "leaves"
ROOT = LEAVES / "lateralRoot.xml.gz"  # <par val="65535" name="compatibility_level"/>
PLAIN = LEAVES / "tutorial1_init.xml.gz"  # no compatibility_level par
INFECTION = LEAVES / "pathogen_infection.xml.gz"  # 65535, and elastic_modulus 10


def _load(scene: dict):
    """(scene, warning messages) of loading ``scene`` (a dict)."""
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sc = load_scene(scene)
    return sc, [str(x.message) for x in w]


def _springs(sc):
    return [e for e in sc.effects if e in ("wall_springs", "wall_elements")]


def _leaf_with_level(tmp_path, level) -> str:
    """The small tutorial leaf with ``<par name="compatibility_level" val=level>``."""
    t, params = read_leafml(PLAIN, with_params=True)
    params["compatibility_level"] = level
    p = tmp_path / f"leaf_{level}.xml"
    write_leafml(p, t, params=params)
    return str(p)


@pytest.mark.parametrize("level, spring, slides", [
    (0, "wall_springs", False), (4, "wall_springs", False), (2, "wall_springs", True),
    (1, "wall_elements", True), (5, "wall_elements", True), (0xFFFF, "wall_elements", True)])
def test_integer_levels(level, spring, slides):
    sc, msgs = _load({"mechanics": {"compatibility_level": level}})
    assert _springs(sc) == [spring]
    # the default effects with the level's spring term in place of the classic one
    assert list(sc.effects) == [spring if e == "wall_springs" else e for e in DEFAULT_EFFECTS]
    assert sc.mechanics_options().terms == ("area", spring)
    sliding = [m for m in msgs if "wall sliding" in m]
    assert len(sliding) == int(slides)
    if slides:
        assert sliding[0].startswith(f"<dict>: compatibility_level {level} asks for "
                                     "VirtualLeaf2021's wall sliding")


def test_file_level_with_and_without_the_par(tmp_path):
    sc, msgs = _load({"tissue": {"leafml": str(ROOT)},
                      "mechanics": {"compatibility_level": "file"}})
    assert _springs(sc) == ["wall_elements"]
    assert [m for m in msgs if "wall sliding" in m] == [
        m for m in msgs if m.startswith("lateralRoot.xml.gz: compatibility_level 65535 asks")]
    assert len([m for m in msgs if "wall sliding" in m]) == 1
    # no par: VirtualLeaf's default 0xFFFF
    sc, msgs = _load({"tissue": {"leafml": str(PLAIN)},
                      "mechanics": {"compatibility_level": "file"}})
    assert _springs(sc) == ["wall_elements"]
    assert any(m.startswith("tutorial1_init.xml.gz: compatibility_level 65535") for m in msgs)
    # the file's own level, classic
    sc, msgs = _load({"tissue": {"leafml": _leaf_with_level(tmp_path, 0)},
                      "mechanics": {"compatibility_level": "file"}})
    assert _springs(sc) == ["wall_springs"]
    assert not [m for m in msgs if "wall sliding" in m]
    sc, _ = _load({"tissue": {"leafml": _leaf_with_level(tmp_path, 2)},
                   "mechanics": {"compatibility_level": "file"}})
    assert _springs(sc) == ["wall_springs"]


def test_wall_elements_from_a_file_run_with_virtualleafs_defaults():
    """The file's ``elastic_modulus`` (10 in pathogen_infection.xml) is not taken, as no other
    ``<par>`` is, and VirtualLeaf2021 does not read it from a file either
    (``Parameter::AssignValToPar`` has no branch for it): 50 and 1.15 unless the scene says."""
    sc, _ = _load({"tissue": {"leafml": str(INFECTION)},
                   "mechanics": {"compatibility_level": "file"},
                   "effects": {"enabled": ["area"]}})
    assert sc.effects == ("area", "wall_elements")
    p = sc.mech_params()
    assert (float(p.elastic_modulus), float(p.elastic_limit)) == (50.0, 1.15)
    sc, _ = _load({"tissue": {"leafml": str(INFECTION)},
                   "mechanics": {"compatibility_level": "file", "elastic_modulus": 10.0},
                   "effects": {"enabled": ["area"]}})
    assert float(sc.mech_params().elastic_modulus) == 10.0


def test_a_given_effects_list_agrees_or_is_refused():
    sc, _ = _load({"mechanics": {"compatibility_level": 0xFFFF},
                   "effects": {"enabled": ["area", "wall_elements", "growth"]}})
    assert sc.effects == ("area", "wall_elements", "growth")
    sc, _ = _load({"mechanics": {"compatibility_level": 0},
                   "effects": {"enabled": ["area", "division"]}})  # neither: the level's added
    assert sc.effects == ("area", "wall_springs", "division")
    with pytest.raises(SceneError) as e:
        _load({"mechanics": {"compatibility_level": 0xFFFF},
               "effects": {"enabled": ["area", "wall_springs"]}})
    assert str(e.value) == (
        "<dict>: effects.enabled: names 'wall_springs', but mechanics.compatibility_level = "
        "65535 gives 'wall_elements'; name 'wall_elements' or neither spring term, or drop "
        "mechanics.compatibility_level")


def test_conflicts_and_bad_values_are_one_line():
    cases = [
        ({"tissue": {"leafml": str(ROOT)}, "mechanics": {"compatibility_level": "file"},
          "effects": {"enabled": ["area", "wall_springs"]}},
         "<dict>: effects.enabled: names 'wall_springs', but mechanics.compatibility_level = "
         "'file' (lateralRoot.xml.gz's level 65535) gives 'wall_elements'"),
        ({"mechanics": {"compatibility_level": "file"}},
         "<dict>: mechanics.compatibility_level: \"file\" takes the level from the tissue's "
         "LeafML file, but the tissue is tissue.start; give tissue.leafml or an integer level"),
        ({"mechanics": {"compatibility_level": -1}},
         "<dict>: mechanics.compatibility_level: expected an integer >= 0 (VirtualLeaf's "
         "compatibility_level: 0 classic, 65535 its default) or \"file\" (the [tissue] leafml "
         "file's), got -1"),
        ({"mechanics": {"compatibility_level": 1.0}}, "got a float (1.0)"),
        ({"mechanics": {"compatibility_level": True}}, "got a boolean (True)"),
        ({"mechanics": {"compatibility_level": "FILE"}}, "got a string ('FILE')"),
        ({"mechanics": {"compatibility_level": 0}, "effects": {"enabled": ["growth"]}},
         "<dict>: mechanics.compatibility_level: decides the wall-spring term ('wall_springs'), "
         "but effects.enabled = ['growth'] has no mechanics term"),
    ]
    for scene, start in cases:
        with pytest.raises(SceneError) as e:
            _load(scene)
        msg = str(e.value)
        assert "\n" not in msg
        assert msg.startswith(start) or start in msg, msg


def test_cli_exit_2_with_one_line(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text('[tissue]\nstart = "grid"\n[mechanics]\ncompatibility_level = 65535\n'
                     '[effects]\nenabled = ["area", "wall_springs"]\n')
    assert _cli.main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"jaxleaf: error: {scene}: effects.enabled: names 'wall_springs', but "
                   "mechanics.compatibility_level = 65535 gives 'wall_elements'; name "
                   "'wall_elements' or neither spring term, or drop mechanics.compatibility_level"]
    assert not (tmp_path / "o").exists()
    # "file" without a LeafML tissue, given with --set
    scene.write_text('[tissue]\nstart = "grid"\n')
    assert _cli.main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet",
                      "--set", "mechanics.compatibility_level=file"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"jaxleaf: error: {scene}: --set mechanics.compatibility_level: \"file\" takes")


def test_resolved_scene_reloads_to_the_same_terms(tmp_path):
    for level in (0, 0xFFFF, "file"):
        sc, _ = _load({"tissue": {"leafml": str(ROOT)},
                       "mechanics": {"compatibility_level": level}})
        text = sc.to_toml()
        data = tomllib.loads(text)
        assert data["mechanics"]["compatibility_level"] == level
        # the written scene (a run's scene.toml) names the resolved spring term
        assert _springs(sc)[0] in data["effects"]["enabled"]
        assert {"wall_springs", "wall_elements"} - set(data["effects"]["enabled"]) != set()
        p = tmp_path / "again.toml"
        p.write_text(text)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            again = load_scene(p)
        assert again.effects == sc.effects


def test_absent_key_changes_nothing():
    """No key: no ``compatibility_level`` in the resolved settings or the written scene, and the
    effects are exactly what the file names (or the defaults); no shipped config sets it."""
    sc, msgs = _load({})
    assert list(sc.effects) == DEFAULT_EFFECTS and msgs == []
    assert "compatibility_level" not in sc.data["mechanics"]
    assert "compatibility_level" not in sc.to_toml()
    sc, _ = _load({"effects": {"enabled": ["area", "wall_elements"]}})
    assert sc.effects == ("area", "wall_elements")
    configs = sorted(CONFIGS.glob("*.toml"))
    assert len(configs) > 5
    for p in configs:  # none sets the key (loading each one is tests/scene/test_scene.py's)
        assert "compatibility_level" not in tomllib.loads(p.read_text()).get("mechanics", {}), p
    for p in (CONFIGS / "demo.toml", CONFIGS / "tutorial1c.toml"):  # a start, a LeafML file
        raw = tomllib.loads(p.read_text())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sc = load_scene(p)
        named = raw.get("effects", {}).get("enabled", DEFAULT_EFFECTS)
        assert set(sc.effects) == set(named), p


@pytest.mark.slow  # 155 s on the loaded 2-core machine (164 cells, 3 steps, two runs)
def test_lateral_root_file_level_runs_as_the_explicit_scene():
    """The shipped LateralRoot scene with its spring term taken from its VirtualLeaf file
    (``compatibility_level = "file"``: lateralRoot.xml's 65535, so ``wall_elements`` with
    VirtualLeaf's defaults) runs the same three growth steps, bit for bit, as the scene that
    names ``wall_elements`` itself."""
    import numpy as np

    path = CONFIGS / "lateral_root.toml"
    explicit = load_scene(path, **{"run.steps": 3})
    effects = [e for e in explicit.effects if e != "wall_elements"]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        from_file = load_scene(path, **{"run.steps": 3, "effects.enabled": effects,
                                        "mechanics.compatibility_level": "file"})
    assert any("lateralRoot.xml" in str(x.message) and "wall sliding" in str(x.message)
               for x in w)
    assert from_file.mechanics_options().terms == explicit.mechanics_options().terms
    a, b = explicit.simulation(), from_file.simulation()
    a.run(3)
    b.run(3)
    np.testing.assert_array_equal(a.tissue.pos, b.tissue.pos)
    assert a.tissue.n_cells == b.tissue.n_cells
    for x, y in zip(a.tissue.element_arrays(), b.tissue.element_arrays()):
        np.testing.assert_array_equal(x, y)
