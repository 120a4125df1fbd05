"""The shipped chemistry scenes (Figs. 3-5, Meinhardt, Turing): each loads, runs a few steps from
``jaxleaf run`` with small ``--set`` overrides, and draws cells by a chemical (walls by PIN where
the model has PIN). The slow tier runs them longer and checks the figure's mechanism."""

import csv
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from jaxleaf import load_scene, read_snapshot, run
from jaxleaf._cli import main as cli_main
from jaxleaf._stats import cell_neighbours
from jaxleaf._tissue import WALL_SOURCE
from jaxleaf.models._base import margin_cells

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
#: scene -> (model, colour chemical, wall chemical, small overrides for a fast run)
SCENES = {
    "fig3_morphogen": ("morphogen", "morphogen", "", ["run.steps=3"]),
    "fig4_venation": ("venation", "auxin", "pin", ["run.steps=3"]),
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


@pytest.mark.parametrize("name", SCENES)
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


def test_meinhardt_starts_from_sixteen_cells():
    t = _load("meinhardt").tissue
    assert t.n_cells == 16 and t.chem_names == ("Y", "A", "H", "S")


def test_turing_full_grid():
    t = _load("turing").tissue
    assert t.n_cells == 2500


def test_cli_subprocess_smoke(tmp_path):
    """``jaxleaf run`` as a separate process (the installed entry point's code path)."""
    env = dict(os.environ, JAXLEAF_CACHE_DIR="")
    code = "import sys; from jaxleaf._cli import main; sys.exit(main(sys.argv[1:]))"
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


def _fig4_state(steps):
    t = run(_load("fig4_venation", [f"run.steps={steps}"]), progress=False).tissue
    a = t.chem[:, 0]
    y = np.array([t.pos[r].mean(axis=0)[1] for r in t.cells])
    depth = (y.max() - y) / (y.max() - y.min())  # 0 at the tip, 1 at the base
    w = t.wall_chem_array()[..., 0]
    best, total = {}, np.zeros(t.n_cells)  # each cell's most PIN-loaded membrane
    for wi, (c1, c2, _) in enumerate(t.topology.wall_keys):
        for side, cell, nb in ((0, c1, c2), (1, c2, c1)):
            if cell >= 0:
                total[cell] += w[wi, side]
                if cell not in best or w[wi, side] > best[cell][0]:
                    best[cell] = (w[wi, side], nb)
    return t, a, depth, best, total


def test_fig4_auxin_wave_travels_from_the_tip_toward_the_base():
    """Fig. 4 on VirtualLeaf's 293-cell leaf: auxin entering at the tip walls moves toward the base
    (auxin-weighted depth and the share in the basal half grow; the maximum leaves the tip) and
    the cells holding PIN (>= 5 % of the most loaded cell) point it at their neighbour with the
    most auxin. Measured: depth 0.14 -> 0.55, basal share 0.00 -> 0.62, maximum at depth 0.67."""
    early = _fig4_state(50)  # t = 500
    late = _fig4_state(400)  # t = 4000
    _, a0, depth0, _, _ = early
    assert np.sum(a0 * depth0) / np.sum(a0) < 0.2 and a0[depth0 > 0.5].sum() / a0.sum() < 0.02
    assert depth0[int(np.argmax(a0))] < 0.2
    t, a, depth, best, total = late
    assert np.sum(a * depth) / np.sum(a) > 0.4
    assert a[depth > 0.5].sum() / a.sum() > 0.4
    assert depth[int(np.argmax(a))] > 0.5
    nb = cell_neighbours(t)
    loaded = [c for c in range(t.n_cells) if total[c] >= 0.05 * total.max()]
    assert len(loaded) > 30
    up = [best[c][1] == max(nb[c], key=lambda j: a[j]) for c in loaded]
    assert np.mean(up) > 0.9


@pytest.mark.xfail(strict=True, reason="no completed tip-to-base channel forms: the travelling "
                   "auxin peaks leave no trail of polarised cells (README, Fig. 4)")
def test_fig4_channel_of_polarised_cells_from_the_tip():
    """The channel of Fig. 4C: from a source-wall cell, a file of neighbouring cells, each with
    most of its membrane PIN (> 50 %, and >= 10 % of the largest membrane amount) on the wall to
    the next one, reaching the basal half of the leaf, and carrying more PIN than the off-path
    cells at the same depth. Fails today: the longest such file is 3-5 cells."""
    t, a, depth, best, total = _fig4_state(400)
    wmax = max(v for v, _ in best.values())
    sources = {k[0] for k, v in t.wall_type.items() if v == WALL_SOURCE}
    paths = []
    for s in sources:
        path = [s]
        while True:
            v, nxt = best[path[-1]]
            if nxt < 0 or nxt in path or v < 0.5 * total[path[-1]] or v < 0.1 * wmax:
                break
            path.append(nxt)
        paths.append(path)
    path = max(paths, key=len)
    assert depth[path[-1]] > 0.5, (len(path), depth[path[-1]])
    on = np.array([total[c] for c in path])
    off = np.array([np.median([total[j] for j in range(t.n_cells) if j not in path
                               and abs(depth[j] - depth[c]) < 0.05]) for c in path])
    assert np.all(on > 2 * off)


@pytest.mark.slow
def test_fig5_auxin_growth_central_then_perimeter_maxima(tmp_path):
    """The shipped Fig. 5 scene (to 130 cells): auxin first collects in the centre of the small
    cluster (inner cells hold ~2x their share), later the centre is drained and the maxima sit in
    the outer half of the tissue."""
    res = run(_load("fig5_auxin_growth", ["run.max_cells=130", "run.save_every=5"]),
              out=tmp_path / "fig5", progress=False, render=False)
    assert res.tissue.n_cells >= 130

    def radial(t):
        cen = np.array([t.pos[r].mean(axis=0) for r in t.cells])
        a = t.areas()
        r = np.hypot(*(cen - (cen * a[:, None]).sum(0) / a.sum()).T)
        return r / r[margin_cells(t)].mean()

    def enrichment(t):  # auxin share of the cells within half the radius over their cell share
        inner, c = radial(t) < 0.5, t.chem[:, 0]
        return (c[inner].sum() / c.sum()) / inner.mean() if inner.any() else np.nan

    frames = [read_snapshot(f) for f in res.frames]
    early = [t for t in frames if 8 < t.n_cells <= 20 and not margin_cells(t).all()]
    late = [t for t in frames if t.n_cells >= 100]
    assert len(early) >= 5 and len(late) >= 2
    assert np.nanmean([enrichment(t) for t in early]) > 1.5
    assert np.mean([not margin_cells(t)[np.argmax(t.chem[:, 0])] for t in early]) >= 0.5
    assert np.nanmean([enrichment(t) for t in late]) < 0.8
    assert all(radial(t)[np.argmax(t.chem[:, 0])] > 0.5 for t in late)


@pytest.mark.slow
def test_turing_spots():
    res = run(_load("turing", ["tissue.nx=20", "tissue.ny=20", "run.steps=25"]),
              progress=False)
    t = res.tissue
    A = t.chem[:, 0]
    nb = cell_neighbours(t)
    peaks = [i for i in range(t.n_cells) if all(A[i] > A[j] for j in nb[i])]
    assert len(peaks) >= 5 and A.std() / A.mean() > 0.5
