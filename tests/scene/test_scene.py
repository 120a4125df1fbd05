"""Scene files: validation of every bad input, defaults, overrides, effect selection."""

import math
import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO

from jaxleaf.scene.scene import (
    DEFAULT_EFFECTS,
    SceneError,
    dumps_toml,
    load_scene,
    parse_set,
    parse_value,
)

CONFIGS = REPO / "configs"


def scene_file(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def bad(tmp_path, text, key, *fragments, sets=()):
    """Load ``text``; assert one SceneError line naming the file and ``key``."""
    p = scene_file(tmp_path, text)
    with pytest.raises(SceneError) as ei:
        load_scene(p, sets=sets)
    e = ei.value
    msg = str(e)
    assert "\n" not in msg, msg
    assert msg.startswith(str(p)), msg
    assert e.key == key, msg
    for f in fragments:
        assert f in msg, msg
    return msg


# ----------------------------------------------------------------------------- bad input


def test_unknown_section_suggests(tmp_path):
    bad(tmp_path, "[mechanic]\nT = 1\n", "mechanic", "did you mean 'mechanics'")


def test_unknown_key_suggests(tmp_path):
    msg = bad(tmp_path, "[mechanics]\nlambda_lenght = 10\n", "mechanics.lambda_lenght",
              "unknown key", "did you mean 'lambda_length'")
    assert "allowed:" in msg


def test_unknown_effect_suggests(tmp_path):
    bad(tmp_path, '[effects]\nenabled = ["area", "wall_spring"]\n', "effects.enabled",
        "'wall_spring'", "did you mean 'wall_springs'")


def test_unknown_run_key(tmp_path):
    bad(tmp_path, "[run]\nstpes = 3\n", "run.stpes", "did you mean 'steps'")


@pytest.mark.parametrize("text,key,frag", [
    ('[mechanics]\nT = "hot"\n', "mechanics.T", "expected a number"),
    ("[run]\nsteps = 10.5\n", "run.steps", "expected an integer"),
    ("[run]\nsteps = true\n", "run.steps", "expected an integer"),
    ("[mechanics]\ncheck_simple = 1\n", "mechanics.check_simple", "expected true or false"),
    ('[effects]\nenabled = "area"\n', "effects.enabled", "expected a list of strings"),
    ("[effects]\nenabled = [1, 2]\n", "effects.enabled", "expected a list of strings"),
    ("[mechanics]\nlambda_length = true\n", "mechanics.lambda_length", "expected a number"),
    ("[run]\ndtype = 64\n", "run.dtype", "expected a string"),
    ("run = 5\n", "run", "expected a table"),
    ("description = 5\n", "description", "expected a string"),
])
def test_wrong_types(tmp_path, text, key, frag):
    bad(tmp_path, text, key, frag)


@pytest.mark.parametrize("text,key,frag", [
    ("[mechanics]\nlambda_length = -1\n", "mechanics.lambda_length", "must be >= 0"),
    ("[mechanics]\nmc_stepsize = 0\n", "mechanics.mc_stepsize", "must be > 0"),
    ("[mechanics]\nedge_rest_length = -3\n", "mechanics.edge_rest_length", "must be > 0"),
    ("[mechanics]\nT = -1\n", "mechanics.T", "must be >= 0"),
    ("[mechanics]\nmax_sweeps = 0\n", "mechanics.max_sweeps", "must be >= 1"),
    ("[run]\nsteps = -5\n", "run.steps", "must be >= 0"),
    ("[run]\nsave_every = 0\n", "run.save_every", "must be >= 1"),
    ("[growth]\ncell_expansion_rate = -5\n", "growth.cell_expansion_rate", "must be >= 0"),
    ("[growth]\nrel_cell_div_threshold = 0\n", "growth.rel_cell_div_threshold", "must be > 0"),
    ("[topology]\nyielding_threshold = 0\n", "topology.yielding_threshold", "must be > 0"),
    ("[topology]\ncollapse_node_threshold = 0.5\n", "topology.collapse_node_threshold", "< 0.5"),
    ("[tissue]\nstart = \"one_cell\"\nradius = -10\n", "tissue.radius", "must be > 0"),
    ("[tissue]\nstart = \"one_cell\"\nn = 2\n", "tissue.n", "must be >= 3"),
    ("[tissue]\nstart = \"grid\"\nnx = 0\n", "tissue.nx", "must be >= 1"),
])
def test_out_of_range(tmp_path, text, key, frag):
    bad(tmp_path, text, key, frag)


@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
def test_non_finite(tmp_path, value):
    bad(tmp_path, f"[mechanics]\nT = {value}\n", "mechanics.T", "must be finite")


@pytest.mark.parametrize("text,key,frag", [
    ('[mechanics]\ncriterion = "virtualeaf"\n', "mechanics.criterion",
     "did you mean 'virtualleaf'"),
    ('[mechanics]\nproposal = "circle"\n', "mechanics.proposal", "allowed: disk, square"),
    ('[run]\ndtype = "float16"\n', "run.dtype", "allowed: float32, float64"),
    ('[tissue]\nstart = "hexagons"\n', "tissue.start", "did you mean 'hex'"),
])
def test_bad_choices(tmp_path, text, key, frag):
    bad(tmp_path, text, key, frag)


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="no such scene file") as ei:
        load_scene(tmp_path / "nope.toml")
    assert str(tmp_path / "nope.toml") in str(ei.value)


def test_invalid_toml(tmp_path):
    p = scene_file(tmp_path, "[run\nsteps = 3\n")
    with pytest.raises(SceneError, match="not valid TOML") as ei:
        load_scene(p)
    assert "\n" not in str(ei.value)


def test_missing_snapshot_file(tmp_path):
    bad(tmp_path, '[tissue]\nsnapshot = "missing.npz"\n', "tissue.snapshot", "no such file",
        "missing.npz")


def test_missing_leafml_file(tmp_path):
    bad(tmp_path, '[tissue]\nleafml = "leaf.xml"\n', "tissue.leafml", "no such file")


def test_corrupt_snapshot(tmp_path):
    pytest.importorskip("jaxleaf.io.snapshot")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    bad(tmp_path, '[tissue]\nsnapshot = "junk.npz"\n', "tissue.snapshot", "junk.npz")


def test_two_tissue_sources(tmp_path):
    (tmp_path / "s.npz").write_bytes(b"")
    bad(tmp_path, '[tissue]\nstart = "grid"\nsnapshot = "s.npz"\n', "tissue.snapshot",
        "conflicts with tissue.start")


def test_size_parameter_of_another_start(tmp_path):
    bad(tmp_path, '[tissue]\nstart = "one_cell"\nnx = 3\n', "tissue.nx",
        "not a parameter of start = 'one_cell'", "allowed: n, radius")


def test_size_parameter_with_snapshot(tmp_path):
    (tmp_path / "s.npz").write_bytes(b"")
    bad(tmp_path, '[tissue]\nsnapshot = "s.npz"\nradius = 3\n', "tissue.radius",
        "tissue.start only")


def test_cell_length_needs_target(tmp_path):
    bad(tmp_path, '[effects]\nenabled = ["area", "cell_length"]\n'
        '[cell_length]\nlambda_celllength = 5\n',
        "cell_length.target_length", "required when effect 'cell_length' is enabled")


def test_cell_length_needs_lambda(tmp_path):
    bad(tmp_path, '[effects]\nenabled = ["area", "cell_length"]\n'
        '[cell_length]\ntarget_length = 60\n',
        "cell_length.lambda_celllength", "required")


def test_chemistry_needs_model(tmp_path):
    bad(tmp_path, '[effects]\nenabled = ["chemistry"]\n', "chemistry.model", "required")


def test_min_sweeps_above_max(tmp_path):
    bad(tmp_path, "[mechanics]\nmin_sweeps = 5\nmax_sweeps = 3\n", "mechanics.min_sweeps",
        "must not exceed")


def test_max_cells_not_above_initial(tmp_path):
    bad(tmp_path, '[tissue]\nstart = "grid"\n[run]\nmax_cells = 9\n', "run.max_cells",
        "initial tissue's 9 cells")


def test_model_without_chemistry(tmp_path):
    bad(tmp_path, "[model]\nD = 0.1\n", "model", "without a [chemistry] section")


def test_unknown_color_by(tmp_path):
    bad(tmp_path, '[output]\ncolor_by = "aera"\n', "output.color_by", "did you mean 'area'")


def test_unknown_walls_by(tmp_path):
    bad(tmp_path, '[output]\nwalls_by = "PIN"\n', "output.walls_by", "unknown wall chemical")


def test_bad_set_override(tmp_path):
    p = scene_file(tmp_path, "")
    with pytest.raises(SceneError, match="expected section.key=value"):
        load_scene(p, sets=["runsteps"])
    with pytest.raises(SceneError, match="section.key"):
        load_scene(p, sets=["steps=3"])
    with pytest.raises(SceneError) as ei:
        load_scene(p, sets=["run.stpes=3"])
    assert ei.value.key == "--set run.stpes" and "did you mean 'steps'" in str(ei.value)
    with pytest.raises(SceneError) as ei:
        load_scene(p, sets=["run.steps=-1"])
    assert ei.value.key == "--set run.steps"


def test_unknown_chemistry_model(tmp_path):
    pytest.importorskip("jaxleaf.models")
    bad(tmp_path, '[effects]\nenabled = ["chemistry"]\n[chemistry]\nmodel = "morphogn"\n',
        "chemistry.model", "did you mean 'morphogen'")


def test_bad_model_parameter(tmp_path):
    pytest.importorskip("jaxleaf.models")
    bad(tmp_path, '[effects]\nenabled = ["chemistry"]\n[chemistry]\nmodel = "morphogen"\n'
        '[model]\ntheta9 = 1\n', "model.theta9", "theta9")
    bad(tmp_path, '[effects]\nenabled = ["chemistry"]\n[chemistry]\nmodel = "morphogen"\n'
        '[model]\ntheta1 = "x"\n', "model.theta1", "expected a number")


def test_bad_chemistry_solver(tmp_path):
    pytest.importorskip("jaxleaf.chemistry.solver")
    bad(tmp_path, '[effects]\nenabled = ["chemistry"]\n[chemistry]\nmodel = "morphogen"\n'
        'solver = "rk99"\n', "chemistry.solver", "rk99")


# ----------------------------------------------------------------------------- accepted input


def test_empty_scene_defaults(tmp_path):
    sc = load_scene(scene_file(tmp_path, ""))
    assert sc.effects == tuple(DEFAULT_EFFECTS)
    assert sc.data["tissue"] == {"start": "one_cell", "n": 10, "radius": 10.0}
    m = sc.data["mechanics"]
    assert (m["lambda_length"], m["T"], m["mc_stepsize"], m["energy_threshold"],
            m["rel_perimeter_stiffness"], m["edge_rest_length"]) == (100.0, 1.0, 0.4, 1000.0,
                                                                     2.0, 3.09017)
    g, tp = sc.data["growth"], sc.data["topology"]
    assert (g["cell_expansion_rate"], g["rel_cell_div_threshold"]) == (5.0, 2.0)
    assert (tp["yielding_threshold"], tp["collapse_node_threshold"]) == (4.0, 0.05)
    assert sc.tissue.n_cells == 1 and sc.tissue.n_nodes == 10
    assert sc.max_cells is None


def test_int_accepted_for_float(tmp_path):
    sc = load_scene(scene_file(tmp_path, "[mechanics]\nT = 2\n"))
    assert sc.data["mechanics"]["T"] == 2.0 and isinstance(sc.data["mechanics"]["T"], float)


def test_division_without_growth_is_fine(tmp_path):
    sc = load_scene(scene_file(tmp_path, '[effects]\nenabled = ["area", "division"]\n'))
    hk = sc.housekeeping()
    assert hk.growth is False and hk.division is True
    assert sc.topology_options().division and not sc.topology_options().yielding


def test_effect_selection_builds_only_what_is_enabled(tmp_path):
    sc = load_scene(scene_file(tmp_path, '[effects]\nenabled = ["area", "wall_springs"]\n'))
    assert sc.mechanics_options().terms == ("area", "wall_springs")
    assert sc.housekeeping() is None and sc.topology_options() is None
    assert sc.chemistry() is None
    sim = sc.simulation()
    assert sim.chemistry is None and sim.housekeeping is None and sim.topology is None
    assert not sim.ham.needs_moments  # no CellLength term: moments never computed
    assert [type(t).__name__ for t in sim.ham.terms] == ["AreaTerm", "WallSprings"]

    sc = load_scene(scene_file(tmp_path, '[effects]\nenabled = ["growth"]\n'))
    assert sc.mechanics_options() is None and sc.simulation().mechanics is None


def test_cell_length_sets_per_cell_fields(tmp_path):
    sc = load_scene(scene_file(tmp_path, """\
        [tissue]
        start = "grid"
        [effects]
        enabled = ["area", "wall_springs", "cell_length"]
        [cell_length]
        target_length = 42
        lambda_celllength = 7
    """))
    np.testing.assert_array_equal(sc.tissue.cell["target_length"], 42.0)
    np.testing.assert_array_equal(sc.tissue.cell["lambda_length"], 7.0)
    assert sc.simulation().ham.needs_moments


def test_disabled_effect_parameters_are_ignored(tmp_path):
    sc = load_scene(CONFIGS / "fig2c_elongation.toml",
                    sets=['effects.enabled=["area", "wall_springs", "growth"]'])
    assert not sc.simulation().ham.needs_moments
    assert np.all(sc.tissue.cell["lambda_length"] == 0)


def test_set_values_parsed_as_toml(tmp_path):
    assert parse_value("10") == 10 and parse_value("1e-3") == 1e-3
    assert parse_value("true") is True and parse_value('["a", "b"]') == ["a", "b"]
    assert parse_value('"x y"') == "x y" and parse_value("virtualleaf") == "virtualleaf"
    assert parse_set("run.steps = 5") == ("run.steps", 5)
    assert parse_set("output.color_by=cell_type") == ("output.color_by", "cell_type")


def test_overrides_every_form(tmp_path):
    p = scene_file(tmp_path, "[run]\nsteps = 100\n")
    assert load_scene(p, sets=["run.steps=7"]).steps == 7
    assert load_scene(p, run__steps=8).steps == 8
    assert load_scene(p, run={"steps": 9, "seed": 3}).seed == 3
    assert load_scene(p, **{"run.steps": 11}).steps == 11
    sc = load_scene(p, sets=["mechanics.criterion=per_node", "tissue.start=hex", "tissue.nx=2"])
    assert sc.data["mechanics"]["criterion"] == "per_node" and sc.tissue.n_cells == 8
    assert load_scene(p, sets=["run.max_cells=0"]).max_cells is None


def test_set_tissue_source_replaces_the_files(tmp_path):
    snap = pytest.importorskip("jaxleaf.io.snapshot")
    from jaxleaf.tissue.construct import hex_tissue

    snap.write_snapshot(tmp_path / "s.npz", hex_tissue(2, 2))
    p = scene_file(tmp_path, '[tissue]\nstart = "grid"\nnx = 5\n')
    sc = load_scene(p, sets=[f"tissue.snapshot={tmp_path / 's.npz'}"])
    assert sc.tissue.n_cells == 4 and "start" not in sc.data["tissue"]
    sc = load_scene(p, sets=["tissue.start=hex"])  # nx = 5 is a hex parameter too
    assert sc.tissue.n_cells == 5 * 4


def test_dict_scene():
    sc = load_scene({"tissue": {"start": "grid", "nx": 2, "ny": 2}, "run": {"steps": 3}})
    assert sc.tissue.n_cells == 4 and sc.path == "<dict>"


def test_resolved_scene_round_trips(tmp_path):
    sc = load_scene(CONFIGS / "fig2c_elongation.toml", sets=["run.steps=5"])
    text = sc.to_toml()
    again = load_scene(scene_file(tmp_path, text, "resolved.toml"))
    assert again.data == sc.data
    assert tomllib.loads(text)["run"]["steps"] == 5


def test_toml_writer_round_trip():
    data = {
        "description": 'line one\nline "two"\t\\ end',
        "a": {"x": 1, "y": -2.5, "z": math.inf, "b": True, "s": "é ünï", "l": [1.0, 2.0],
              "e": [], "ls": ["a", "b"]},
        "model": {"D": [0.1, 0.2], "nested": {"k": 3}},
        "odd key": {"with space": 1},
    }
    back = tomllib.loads(dumps_toml(data))
    assert back == data
    assert math.isnan(tomllib.loads(dumps_toml({"a": {"v": math.nan}}))["a"]["v"])


def test_shipped_configs_load():
    names = sorted(p.name for p in CONFIGS.glob("*.toml"))
    for n in ("demo.toml", "fig2a_stiff_margin.toml", "fig2b_soft_margin.toml",
              "fig2c_elongation.toml"):
        assert n in names
    for p in CONFIGS.glob("*.toml"):
        if p.name.startswith(("fit_", "screen_")):
            continue  # fit and screen files have their own loaders and tests
        load_scene(p)
    a = load_scene(CONFIGS / "fig2a_stiff_margin.toml").data
    b = load_scene(CONFIGS / "fig2b_soft_margin.toml").data
    c = load_scene(CONFIGS / "fig2c_elongation.toml")
    assert a["mechanics"]["rel_perimeter_stiffness"] == 2.0
    assert b["mechanics"]["rel_perimeter_stiffness"] == 1.0
    a2 = {k: v for k, v in a.items() if k != "description"}
    b2 = {k: v for k, v in b.items() if k != "description"}
    b2["mechanics"] = dict(b2["mechanics"], rel_perimeter_stiffness=2.0)
    assert a2 == b2  # Fig. 2A and 2B differ only in the margin stiffness
    assert "cell_length" in c.effects
    for d in (a, b, c.data):  # Tutorial 1B
        m, g = d["mechanics"], d["growth"]
        assert (m["lambda_length"], m["T"], m["mc_stepsize"]) == (100.0, 1.0, 0.4)
        assert (g["cell_expansion_rate"], g["rel_cell_div_threshold"]) == (5.0, 2.0)
        assert d["topology"]["yielding_threshold"] == 4.0


def test_snapshot_start_relative_to_scene(tmp_path):
    snap = pytest.importorskip("jaxleaf.io.snapshot")
    from jaxleaf.tissue.construct import hex_tissue

    (tmp_path / "sub").mkdir()
    snap.write_snapshot(tmp_path / "sub" / "start.npz", hex_tissue(2, 2))
    sc = load_scene(scene_file(tmp_path, '[tissue]\nsnapshot = "sub/start.npz"\n'))
    assert sc.tissue.n_cells == 4
    assert Path(sc.data["tissue"]["snapshot"]).is_absolute()


def test_chemistry_scene_builds_model(tmp_path):
    pytest.importorskip("jaxleaf.chemistry.solver")
    sc = load_scene(scene_file(tmp_path, """\
        [effects]
        enabled = ["area", "wall_springs", "growth", "division", "chemistry"]
        [chemistry]
        model = "morphogen"
        rd_dt = 2.0
        [model]
        theta1 = 0.4
        [output]
        color_by = "morphogen"
    """))
    assert sc.tissue.chem_names == ("morphogen",)
    assert sc.growth_rule() == "model"
    sim = sc.simulation()
    assert sim.chemistry is not None and sim.chemistry.rd_dt == 2.0
    assert float(sim.chemistry.model.theta1) == 0.4
    sc2 = load_scene(sc.path, sets=["growth.rule=constant"])
    assert type(sc2.housekeeping()).__name__ == "ConstantGrowth"


def test_mechanics_only_never_imports_chemistry(tmp_path):
    """The mechanics-only path never imports the chemistry (or diffrax), builds no Chemistry and
    never traces an ODE solve."""
    code = textwrap.dedent(f"""
        import sys
        import jaxleaf
        jaxleaf.enable_x64()
        def chem_modules():
            return {{m for m in sys.modules if m.startswith("jaxleaf.chemistry") or m == "diffrax"
                    or m.startswith("jaxleaf.models")}}
        before = chem_modules()
        print("BEFORE", sorted(before))
        from jaxleaf.scene.scene import load_scene
        sc = load_scene({str(CONFIGS / 'demo.toml')!r}, sets=["run.steps=2"])
        sim = sc.simulation()
        sim.run(2)
        assert sim.chemistry is None
        print("NEW", sorted(chem_modules() - before))
    """)
    env = dict(os.environ, JAXLEAF_CACHE_DIR="")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "BEFORE []" in r.stdout  # import jaxleaf loads no chemistry (lazy)
    assert "NEW []" in r.stdout  # so no chemistry module is loaded: no ODE solve was traced


def test_leafml_parsed_once_per_file_version(tmp_path):
    """A screen loads its scene once per member: the LeafML file is parsed once per version
    (path, size, mtime) and every scene gets its own copy of the tissue."""
    import gzip

    from jaxleaf.scene import scene as _scene

    root = CONFIGS / "leaves" / "tutorial3_init.xml.gz"
    leaf = tmp_path / "leaf.xml"
    leaf.write_bytes(gzip.decompress(root.read_bytes()))
    (tmp_path / "s.toml").write_text('[tissue]\nleafml = "leaf.xml"\n'
                                     '[effects]\nenabled = []\n')
    _scene._LEAFML_CACHE.clear()
    a = load_scene(tmp_path / "s.toml").initial_tissue()
    b = load_scene(tmp_path / "s.toml").initial_tissue()
    assert len(_scene._LEAFML_CACHE) == 1
    np.testing.assert_array_equal(a.pos, b.pos)
    a.pos[0] += 1.0  # independent copies
    assert not np.array_equal(a.pos[0], b.pos[0])
    # a new version of the file (one more byte) is read again
    text = leaf.read_text().replace("<leaf ", "<leaf  ", 1)
    assert text != leaf.read_text()
    leaf.write_text(text)
    load_scene(tmp_path / "s.toml")
    assert len(_scene._LEAFML_CACHE) == 2


def test_scene_load_imports_no_plotting_vtk_or_dask():
    """Start-up of a run or a screen worker: ``import jaxleaf`` and loading a scene with the
    default colour map import neither matplotlib (a colour map other than the default is still
    checked against it, test_outputs), meshio (only writing VTK needs it) nor Dask."""
    code = textwrap.dedent(f"""
        import sys
        import jaxleaf
        from jaxleaf.scene.scene import load_scene
        import jaxleaf.screening.run
        load_scene({str(CONFIGS / 'fig2a_stiff_margin.toml')!r})
        print(sorted(m for m in sys.modules
                     if m.split(".")[0] in ("matplotlib", "meshio", "dask", "distributed")))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=dict(os.environ, JAXLEAF_CACHE_DIR=""), cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout
