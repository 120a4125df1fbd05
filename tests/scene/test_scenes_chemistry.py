"""The shipped chemistry scenes (Figs. 3-5, Meinhardt, Turing): each loads, runs a few steps from
``jaxleaf run`` with small ``--set`` overrides, and draws cells by a chemical (walls by PIN where
the model has PIN). The slow tier runs them longer and checks the figure's mechanism."""

import csv
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO

from jaxleaf import load_scene, read_snapshot, run
from jaxleaf.cli.main import main as cli_main
from jaxleaf.io.stats import (
    cell_neighbours,
    inner_share,
    membrane_polarity,
    radial_positions,
    source_polar_file,
)
from jaxleaf.models._base import margin_cells
from jaxleaf.scene.scene import SceneError
from jaxleaf.tissue.tissue import WALL_SOURCE

CONFIGS = REPO / "configs"
#: scene -> (model, colour chemical, wall chemical, small overrides for a fast run)
SCENES = {
    "fig3_morphogen": ("morphogen", "morphogen", "", ["run.steps=3"]),
    "fig4_venation": ("leaf_venation", "auxin", "pin", ["run.steps=3"]),
    "fig5_auxin_growth": ("auxin_growth", "auxin", "pin", ["run.steps=3"]),
    "meinhardt": ("meinhardt", "Y", "", ["run.steps=3"]),
    "turing": ("turing", "A", "", ["run.steps=2", "tissue.nx=12", "tissue.ny=12"]),
}


@pytest.fixture(autouse=True)
def no_cache(monkeypatch):
    monkeypatch.setenv("JAXLEAF_CACHE_DIR", "")


def _load(name, sets=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown VirtualLeaf parameters of the leaf files
        return load_scene(CONFIGS / f"{name}.toml", sets=list(sets))


@pytest.mark.parametrize("name", SCENES)
def test_scene_declares_model_and_pictures(name):
    model, colour, walls, _ = SCENES[name]
    s = _load(name)
    assert s.enabled("chemistry") and s["chemistry"]["model"] == model
    assert s["output"]["color_by"] == colour and s["output"]["walls_by"] == walls
    assert colour in s.tissue.chem_names
    if walls:
        assert walls in s.tissue.wall_chem_names
    assert s.data.get("description", "").strip()
    assert s.steps > 0


def test_scene_tissues_do_not_depend_on_shared():
    """Leaf files come from configs/leaves/, never from ../shared."""
    for name in SCENES:
        src = _load(name).data["tissue"]
        for k in ("leafml", "snapshot"):
            if k in src:
                assert Path(src[k]).is_relative_to(CONFIGS / "leaves"), src[k]


@pytest.mark.parametrize("name", [  # two of them in the slow tier: default tier under 10 min
    pytest.param(n, marks=pytest.mark.slow) if n in ("meinhardt", "fig5_auxin_growth") else n
    for n in SCENES])
def test_scene_runs_from_the_cli(name, tmp_path, capsys):
    model, colour, walls, sets = SCENES[name]
    out = tmp_path / name
    args = ["run", str(CONFIGS / f"{name}.toml"), "--out", str(out), "-q"]
    for s in sets + ["output.dpi=40", "output.movie=false"]:
        args += ["--set", s]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli_main(args)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "warning" not in cap.err
    rows = list(csv.DictReader(open(out / "summary.csv")))
    steps = int(next(s for s in sets if s.startswith("run.steps=")).split("=")[1])
    assert len(rows) == steps
    assert all(int(r["ode_steps"]) > 0 for r in rows)  # chemistry ran every step
    frames = sorted((out / "frames").glob("*.npz"))
    pics = sorted((out / "pictures").glob("*.png"))
    assert frames and len(pics) == len(frames)
    t = read_snapshot(frames[-1])
    assert np.all(np.isfinite(t.chem)) and t.step == steps
    assert colour in t.chem_names and (not walls or walls in t.wall_chem_names)


def test_fig4_leaf_has_tip_source_walls_and_stays_static():
    s = _load("fig4_venation")
    t = s.tissue
    assert t.n_cells == 293  # VirtualLeaf's tutorial3_init.xml
    src = [k for k, v in t.wall_type.items() if v == WALL_SOURCE]
    assert len(src) == 2 and all(k[1] == -1 for k in src)  # margin walls
    y = t.pos[:, 1]
    for k in src:  # at the tip (the top of the leaf)
        cy = t.pos[t.cells[k[0]]].mean(axis=0)[1]
        assert cy > y.max() - 0.15 * (y.max() - y.min())
    assert s.mechanics_options() is None and s.growth_rule() is None


def test_fig5_perimeter_walls_are_sources():
    t = _load("fig5_auxin_growth").tissue
    margin = [k for k in t.topology.wall_keys if k[1] == -1]
    assert margin and all(t.wall_type.get(k) == WALL_SOURCE for k in margin)


def test_fig3_one_cell_is_the_source():
    t = _load("fig3_morphogen").tissue
    assert t.n_cells == 1 and t.cell["source"].tolist() == [1.0]


def test_meinhardt_is_virtualleafs_file():
    """The file's concentrations, read in the plugin's order (Y, A, H, S): one Y = 1 seed cell
    on the margin, A = 0, H = 7.0879e-215, S = 1; its zero transporters dropped (the model has
    no wall chemicals); VirtualLeaf's convention and the file's rd_dt, ode_accuracy and dt."""
    s = _load("meinhardt")
    t = s.tissue
    assert t.n_cells == 16 and t.chem_names == ("Y", "A", "H", "S") and t.wall_state == {}
    assert np.nonzero(t.chem[:, 0])[0].tolist() == [15] and t.chem[15, 0] == 1.0
    assert np.all(t.chem[:, 1] == 0) and np.all(t.chem[:, 2] == 7.0879e-215)
    assert np.all(t.chem[:, 3] == 1)
    c = s["chemistry"]
    assert (c["convention"], c["rd_dt"], c["ode_accuracy"], c["dt"]) == ("virtualleaf", 5.0,
                                                                          1e-4, 0.05)
    assert s["model"]["constituous_expansion_limit"] == 16.0


def test_leafml_chemicals_must_fit_the_model():
    """A LeafML file's unnamed chemicals are read in the model's order only when the counts
    fit: otherwise one line naming the file and what differs."""
    import tomllib

    data = tomllib.loads((CONFIGS / "meinhardt.toml").read_text())
    data["tissue"]["leafml"] = str(CONFIGS / data["tissue"]["leafml"])
    data["chemistry"]["model"] = "turing"
    del data["model"]
    with pytest.raises(SceneError) as ei:
        load_scene(data)
    msg = str(ei.value)
    assert "\n" not in msg and "tissue.leafml" in msg and "meinhardt_init.xml.gz" in msg
    assert "4 cell chemicals" in msg and "needs 2 (A, H)" in msg


def test_turing_full_grid():
    t = _load("turing").tissue
    assert t.n_cells == 2500


def test_cli_subprocess_smoke(tmp_path):
    """``jaxleaf run`` as a separate process (the installed entry point's code path)."""
    env = dict(os.environ, JAXLEAF_CACHE_DIR="")
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, "run", str(CONFIGS / "turing.toml"),
                        "--out", str(tmp_path / "t"), "--set", "run.steps=1", "--set",
                        "tissue.nx=6", "--set", "tissue.ny=6", "--no-pictures", "-q"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "t" / "summary.csv").is_file()


# ---------------------------------------------------------------------- slow: the mechanisms
@pytest.mark.slow
def test_fig3_morphogen_grows_a_tip_with_three_zones():
    res = run(_load("fig3_morphogen", ["run.max_cells=60"]), progress=False)
    t = res.tissue
    assert t.n_cells >= 60
    m = t.chem[:, 0]
    src = int(np.argmax(t.cell["source"]))
    assert t.cell["source"].sum() == 1 and margin_cells(t)[src] and int(np.argmax(m)) == src
    p = res.scene.data["model"]
    zones = np.where(m > p["theta1"], 2, np.where(m > p["theta2"], 1, 0))
    assert set(zones.tolist()) == {0, 1, 2}


@pytest.fixture(scope="module")
def fig4_frames(tmp_path_factory):
    """The shipped Fig. 4 scene (1500 steps of rd_dt 100), a snapshot every 100 steps."""
    out = tmp_path_factory.mktemp("fig4")
    res = run(_load("fig4_venation", ["run.save_every=100"]), out=out, progress=False,
              render=False)
    return [read_snapshot(f) for f in res.frames]


def _fig4_channel(t):
    """The longest polar PIN file from a source-wall cell (:func:`jaxleaf.io.stats.
    source_polar_file`), each cell's depth (0 at the tip, 1 at the base) and membrane PIN total."""
    y = np.array([t.pos[r].mean(axis=0)[1] for r in t.cells])
    depth = (y.max() - y) / (y.max() - y.min())
    return source_polar_file(t), depth, membrane_polarity(t)[2]


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_fig4_auxin_collects_at_the_margin_then_one_peak_enters_the_blade(fig4_frames):
    """Fig. 4A-B: AUX1 keeps the entering auxin in the epidermis (to step 400 the margin cells
    hold > 90 % of it and the maximum is a margin cell; measured >= 94 %); then it converges into
    one peak that leaves the margin (from step 800 the margin holds < 10 %, measured <= 3 %, and
    the maximum cell alone holds > 20 %, measured 26-64 %)."""
    m = margin_cells(fig4_frames[0])
    early = [t for t in fig4_frames if 0 < t.step <= 400]
    late = [t for t in fig4_frames if t.step >= 800]
    assert len(early) == 4 and len(late) == 8
    for t in early:
        a = t.chem[:, 0]
        assert a[m].sum() > 0.9 * a.sum() and m[np.argmax(a)], t.step
    for t in late:
        a = t.chem[:, 0]
        assert a[m].sum() < 0.1 * a.sum() and not m[np.argmax(a)], t.step
        assert a.max() > 0.2 * a.sum(), t.step


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_fig4_channel_of_polarised_cells_from_the_tip(fig4_frames):
    """Fig. 4C: the travelling peak leaves a trail of polarised cells. From a source-wall cell,
    following each cell's most PIN-loaded membrane gives a connected file that ends at the auxin
    peak (or beside it), lengthens as the peak travels, reaches the basal half of the leaf, and
    whose cells carry far more PIN than the cells at the same depth off the file. Measured: 8
    cells at step 600, 28 cells reaching depth 0.69 at step 1500, >= 37x (median 146x) the PIN.
    (The earlier, stricter rule, more than half of each cell's PIN on the next wall, gives 12 cells
    from the source, all in the margin: it is not what this test checks.)"""
    lengths = []
    for t in fig4_frames:
        if t.step < 600:
            continue
        path, depth, total = _fig4_channel(t)
        peak = int(np.argmax(t.chem[:, 0]))
        assert peak == path[-1] or peak in cell_neighbours(t)[path[-1]], t.step
        lengths.append(len(path))
    assert lengths == sorted(lengths) and lengths[-1] >= 20, lengths
    assert depth[path].max() > 0.5
    on = np.zeros(t.n_cells, bool)
    on[path] = True
    off = np.array([np.median(total[~on & (np.abs(depth - depth[c]) < 0.05)]) for c in path])
    assert np.all(total[path] > 2 * off)
    # VAN3 (bistable: once on it stays on) marks where the peak has passed: the cells it has
    # switched on lie on the file or beside it (measured: 12 of 13 on it, all 13 beside it)
    near = on.copy()
    for c in path:
        near[list(cell_neighbours(t)[c])] = True
    van3 = t.chem[:, 3] > 0.5
    assert van3.sum() >= 5 and np.all(near[van3]) and on[van3].mean() > 0.5


#: VirtualLeaf2021's own AuxinGrowth runs with the Fig. 5 scene's settings (benchmarks/vl_fig5.py)
VL_FIG5 = REPO / "benchmarks" / "results" / "vl_fig5.jsonl"


def _vl_fig5():
    """benchmarks/vl_fig5.py as a module (its statistics and jaxleaf runner)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("vl_fig5", REPO / "benchmarks" / "vl_fig5.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _late_phase(rec):
    """Does a run (a benchmarks/vl_fig5.py record) show Fig. 5's late phase: once the tissue has
    100+ cells the inner cells (within half the radius) hold less than 0.8 of their share of the
    auxin (mean over the frames) and the auxin maximum sits in the outer half in >= 90 % of the
    frames (the bounds the earlier single-seed test asked)."""
    return (rec["late100_frames"] >= 2 and rec["late100_enrich"] < 0.8
            and rec["late100_outer"] >= 0.9)


@pytest.mark.slow
def test_fig5_late_phase_over_seeds_as_in_virtualleaf():
    """Fig. 5's late phase (maxima at the perimeter, centre drained) at VirtualLeaf2021's rate.
    VirtualLeaf's own AuxinGrowth with the scene's settings (benchmarks/results/vl_fig5.jsonl,
    ``benchmarks/vl_fig5.py virtualleaf --variant fig5``, seeds 1-6) shows it in most runs, not
    all (5 of 6: its seed 3 still has the inner cells at 1.11x their share at 150 cells); the
    shipped scene must show it for at least 2 of seeds 1-3 (to 150 cells, a frame every 5 steps,
    the same statistics; measured at 4c10403: seeds 2 and 3, and 4 of seeds 1-5). A single
    seed is no test of it in either engine (jaxleaf's seed 1 drains late, see
    tests/models/test_models.py)."""
    vl_fig5 = _vl_fig5()
    with open(VL_FIG5) as f:
        vl = [r for r in map(json.loads, f) if r["engine"] == "VirtualLeaf2021"
              and r["variant"] == "fig5" and "label" not in r]
    shows = [_late_phase(r) for r in vl]
    assert len(vl) >= 5 and np.mean(shows) >= 2 / 3, [
        (r["seed"], r["late100_enrich"], r["late100_outer"]) for r in vl]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown VirtualLeaf parameters of the leaf file
        jl = [vl_fig5.run_jaxleaf(seed, 150, stride=5) for seed in (1, 2, 3)]
    got = [(r["seed"], r["late100_enrich"], r["late100_outer"]) for r in jl]
    assert sum(_late_phase(r) for r in jl) >= 2, got


def _fig5_early(seed):
    """The shipped Fig. 5 scene while the cluster has 9-20 cells (as ``docs/make_figures.py
    --values fig5`` measures it): the inner cells' auxin share over their cell share (mean over
    those steps) and the fraction of those steps in which an interior cell holds the maximum."""
    sim = _load("fig5_auxin_growth", [f"run.seed={seed}", "run.max_cells=21"]).simulation()
    e, m = [], []
    while sim.tissue.n_cells <= 20 and sim.tissue.step < 3000:
        sim.step()
        t = sim.tissue
        mc = margin_cells(t)
        if not 8 < t.n_cells <= 20 or mc.all():
            continue
        c = t.chem[:, 0]
        share = inner_share(c, radial_positions(t, mc))
        if not np.isnan(share):
            e.append(share)
        m.append(not mc[np.argmax(c)])
    assert len(m) >= 5, seed
    return float(np.mean(e)), float(np.mean(m))


@pytest.mark.slow
def test_fig5_central_phase_over_five_seeds():
    """README, Fig. 5: over seeds 1-5 the inner cells of the 9-20-cell cluster hold more than
    their share of the auxin on average over the seeds (> 1.5x) and for most seeds, and for
    some seeds an interior cell holds the maximum in at least a third of those steps. Measured
    values (docs/images/figures.txt) are seed-dependent and move whenever the random draws of
    the mechanics change; these bounds are what the README claims."""
    enrich, interior = zip(*[_fig5_early(seed) for seed in range(1, 6)])
    assert np.mean(enrich) > 1.5, enrich
    assert sum(x > 1.5 for x in enrich) >= 3, enrich
    assert sum(f >= 1 / 3 for f in interior) >= 2, interior


@pytest.mark.slow
def test_turing_spots():
    res = run(_load("turing", ["tissue.nx=20", "tissue.ny=20", "run.steps=25"]),
              progress=False)
    t = res.tissue
    A = t.chem[:, 0]
    nb = cell_neighbours(t)
    peaks = [i for i in range(t.n_cells) if all(A[i] > A[j] for j in nb[i])]
    assert len(peaks) >= 5 and A.std() / A.mean() > 0.5
