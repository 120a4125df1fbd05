"""What a run leaves to look at, through the real ``jaxleaf`` process: summary.csv's tissue area and
chemical amounts, the growth curve, colour-scale options, ``jaxleaf view`` (one self-contained
HTML page, checked in headless Chromium where it is installed) and ``jaxleaf convert RUN out.pvd``
(a ParaView time series).

Two processes for everything: ``jaxleaf run`` (module fixture), then one process that calls the
``jaxleaf`` entry point for view, convert and render in turn (each a JAX start otherwise).
"""

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, process_env

from jaxleaf.io.snapshot import read_snapshot
from jaxleaf.scene.runner import list_frames

LEAF = REPO / "configs" / "leaves" / "auxin_growth.xml.gz"  # 4 cells, 2 chemicals, 2 transporters

#: Tutorial 1B growth from VirtualLeaf's 4-cell auxin_growth leaf: mechanics only, but the leaf's
#: cell chemicals (c0, c1) and transporters (tr0, tr1) ride along, so the outputs have them.
RUN_ARGS = ["run", REPO / "configs" / "demo.toml", "--set", f"tissue.leafml={LEAF}",
            "--set", "run.steps=40", "--set", "run.save_every=10", "--set", "run.max_cells=0",
            "--set", "output.walls_by=TR1", "--set", "output.scale=log",
            "--set", "output.color_range=frame", "--set", "output.cmap=magma",
            "--set", "output.color_by=c1", "--set", "output.dpi=40",
            "--set", "output.movie=false"]

#: One process, several commands through the real entry point; each one's status and output
#: between markers.
DRIVER = """\
import contextlib, io, json, sys
from jaxleaf.cli.main import main
out = []
for argv in json.loads(sys.argv[1]):
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        rc = main(argv)
    out.append({"argv": argv, "rc": rc, "out": o.getvalue(), "err": e.getvalue()})
print("RESULTS" + json.dumps(out))
"""


def jaxleaf(args, env, cwd):
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def env():
    return process_env()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, env):
    """``jaxleaf run`` as a real process; returns (directory, its stderr)."""
    work = tmp_path_factory.mktemp("outputs")
    r = jaxleaf([*RUN_ARGS, "--out", work / "run"], env, work)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    return work / "run", r.stderr, r.stdout


@pytest.fixture(scope="module")
def commands(run_dir, env):
    """view, convert (.pvd, twice: the second replaces the first), render with scale options
    and the bad inputs of each, in one process."""
    d = run_dir[0]
    (d.parent / "notrun").mkdir()
    argvs = [
        ["view", str(d)],
        ["view", str(d), "--out", str(d.parent / "page.html"), "--color-by", "area",
         "--walls-by", "pin_nope"],
        ["view", str(d.parent / "notrun")],
        ["convert", str(d), str(d.parent / "series.pvd")],
        ["convert", str(d), str(d.parent / "series.pvd")],
        ["render", str(d), "--scale", "linear", "--color-range", "run", "--vmin", "0.1",
         "--vmax", "0.3", "--cmap", "Greys", "--walls-by", "tr1", "--no-movie"],
        ["render", str(d), "--vmax-quantile", "2"],
        ["render", str(d), "--cmap", "viridsi"],
        ["render", str(d), "--scale", "log", "--vmin", "0"],
    ]
    r = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(argvs)], capture_output=True,
                       text=True, env=env, cwd=d.parent, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    return json.loads(r.stdout.split("RESULTS", 1)[1])


def summary(d):
    with open(d / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- run outputs


def test_run_says_what_it_does_and_summary_has_area_and_amounts(run_dir):
    d, err, out = run_dir
    lines = err.splitlines()
    assert lines[0] == ("step 1: the first step compiles the step programs (a later run of this "
                        "scene reads them from the compilation cache) ...")
    assert lines[1].startswith("step 1/40 cells 4 ")
    assert f"rendering 5 pictures into {d / 'pictures'} ..." in err
    assert f"growth:   {d / 'growth.png'}" in out
    rows = summary(d)
    assert list(rows[0])[:5] == ["step", "time", "cells", "nodes", "tissue_area"]
    assert {"total_c0", "total_c1"} <= set(rows[0])
    by_step = {int(r["step"]): r for r in rows}
    for p in list_frames(d)[1:]:  # the host holds the tissue at every frame step
        t = read_snapshot(p)
        r = by_step[t.step]
        a = t.areas()
        assert float(r["tissue_area"]) == pytest.approx(a.sum(), rel=1e-12)
        for i, n in enumerate(t.chem_names):  # amount = concentration x area
            assert float(r[f"total_{n}"]) == pytest.approx(np.dot(t.chem[:, i], a), rel=1e-12)
    assert sum(r["tissue_area"] != "" for r in rows) >= 4


def test_pictures_growth_curve_and_scale_options(run_dir, commands):
    from PIL import Image

    d = run_dir[0]
    assert (d / "growth.png").stat().st_size > 0
    with Image.open(d / "growth.png") as im:
        assert im.size[0] > im.size[1]  # the curve's wide figure, not a tissue picture
    r = commands[5]  # render with linear Greys 0.1..0.3, walls by "tr1"
    assert r["rc"] == 0, r["err"]
    assert r["err"] == f"rendering 5 pictures into {d / 'pictures'} ...\n"  # said first
    assert f"pictures: {d / 'pictures'} (5 PNG)" in r["out"]
    assert f"growth:   {d / 'growth.png'}" in r["out"]
    with Image.open(d / "pictures" / "000040.png") as im:
        px = np.asarray(im.convert("RGB"), int)
    grey = (px[..., 0] == px[..., 1]) & (px[..., 1] == px[..., 2])
    red = (px[..., 0] > px[..., 1] + 60) & (px[..., 0] > px[..., 2] + 60)
    assert grey.mean() > 0.7 and red.sum() > 20  # Greys cells, red transporter lines
    for r, want in ((commands[6], "--vmax-quantile: must be > 0 and <= 1, got 2"),
                    (commands[7], "unknown colour map 'viridsi'; did you mean 'viridis'?"),
                    (commands[8], "a log colour scale needs vmin > 0, got 0")):
        assert r["rc"] == 2 and r["out"] == "", r
        assert r["err"].count("\n") == 1 and r["err"].startswith(f"jaxleaf: error: {d}")
        assert want in r["err"], r["err"]


# ----------------------------------------------------------------------------- ParaView


def test_convert_run_to_pvd_time_series(run_dir, commands):
    d = run_dir[0]
    frames = [read_snapshot(p) for p in list_frames(d)]
    # A mechanics-only run from a LeafML file starts at the file's time and counts one time unit
    # per growth step from there (it once reset the time to the step count: times went back).
    assert [t.time for t in frames] == [frames[0].time + t.step for t in frames]
    assert frames[0].time == 11660.0 and frames[0].step == 0
    for r in commands[3:5]:  # the second conversion replaces the first
        assert r["rc"] == 0, r["err"]
        assert r["out"] == (f"wrote {d.parent / 'series.pvd'}\n"
                            f"wrote {d.parent / 'series_vtu'}\n")
        assert r["err"] == ""
    root = ET.parse(d.parent / "series.pvd").getroot()
    assert root.get("type") == "Collection"
    ds = root.find("Collection").findall("DataSet")
    assert len(ds) == 2 * len(frames) == 10
    assert [float(x.get("timestep")) for x in ds] == [t.time for t in frames for _ in (0, 1)]
    assert [x.get("part") for x in ds] == ["0", "1"] * len(frames)
    assert [x.get("file") for x in ds] == [f"series_vtu/{t.step:06d}_{k}.vtu" for t in frames
                                           for k in ("cells", "walls")]
    assert sorted(p.name for p in (d.parent / "series_vtu").iterdir()) == sorted(
        Path(x.get("file")).name for x in ds)  # nothing else (no leftovers of the first)
    assert not [p for p in d.parent.iterdir() if p.name.startswith(".")]  # no staging left
    meshio = pytest.importorskip("meshio")
    for t in (frames[0], frames[-1]):
        cells = meshio.read(d.parent / "series_vtu" / f"{t.step:06d}_cells.vtu")
        assert len(cells.points) == t.n_nodes
        idx = np.concatenate(cells.cell_data["cell_index"])
        assert sorted(idx) == list(range(t.n_cells))
        walls = meshio.read(d.parent / "series_vtu" / f"{t.step:06d}_walls.vtu")
        assert {"tr0_1", "tr0_2", "tr1_1", "tr1_2"} <= set(walls.cell_data)


def test_pvd_times_are_the_snapshot_times(tmp_path, capsys):
    from jaxleaf import grid, write_snapshot
    from jaxleaf.io.convert import main

    t = grid(2, 2)
    for step, time in ((0, 0.0), (5, 2.5), (9, 7.25)):
        t.step, t.time = step, time
        (tmp_path / "run" / "frames").mkdir(parents=True, exist_ok=True)
        write_snapshot(tmp_path / "run" / "frames" / f"{step:06d}.npz", t)
    assert main([str(tmp_path / "run"), str(tmp_path / "s.pvd"), "-q"]) == 0
    assert capsys.readouterr().err == ""
    ds = ET.parse(tmp_path / "s.pvd").getroot().find("Collection").findall("DataSet")
    assert [float(x.get("timestep")) for x in ds] == [0.0, 0.0, 2.5, 2.5, 7.25, 7.25]


def test_pvd_uses_step_numbers_when_times_go_back(tmp_path, capsys):
    from jaxleaf import grid, write_snapshot
    from jaxleaf.io.convert import main

    t = grid(2, 2)
    (tmp_path / "run" / "frames").mkdir(parents=True)
    for step, time in ((0, 50.0), (5, 2.5), (9, 7.25)):
        t.step, t.time = step, time
        write_snapshot(tmp_path / "run" / "frames" / f"{step:06d}.npz", t)
    assert main([str(tmp_path / "run"), str(tmp_path / "s.pvd"), "-q"]) == 0
    err = capsys.readouterr().err
    assert err == (f"jaxleaf: warning: {tmp_path / 'run'}: snapshot times are not increasing "
                   "(50.0, 2.5, 7.25); the series uses the step numbers as its times\n")
    ds = ET.parse(tmp_path / "s.pvd").getroot().find("Collection").findall("DataSet")
    assert [float(x.get("timestep")) for x in ds] == [0.0, 0.0, 5.0, 5.0, 9.0, 9.0]


def test_pvd_refuses_a_folder_of_other_files(tmp_path, run_dir, capsys):
    from jaxleaf.io.convert import main

    (tmp_path / "x_vtu").mkdir()
    (tmp_path / "x_vtu" / "notes.txt").write_text("mine")
    assert main([str(run_dir[0]), str(tmp_path / "x.pvd")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds other files (notes.txt)" in err
    assert not (tmp_path / "x.pvd").exists() and os.listdir(tmp_path / "x_vtu") == ["notes.txt"]
    # a .pvd named after the run folder writes beside it, not into it
    (tmp_path / "run").symlink_to(run_dir[0], target_is_directory=True)
    assert main([str(tmp_path / "run"), str(tmp_path / "run.pvd"), "-q"]) == 0, capsys.readouterr()
    assert (tmp_path / "run_vtu").is_dir() and not list(run_dir[0].glob("*.vtu"))


# ----------------------------------------------------------------------------- view


def page_json(path: Path) -> dict:
    text = path.read_text()
    m = re.search(r'<script id="data" type="application/json">(.*?)</script>', text, re.S)
    return json.loads(m.group(1))


def test_view_page_is_self_contained_and_holds_every_frame(run_dir, commands):
    d = run_dir[0]
    r = commands[0]
    assert r["rc"] == 0, r["err"]
    assert r["err"] == f"reading 5 frames of {d} ...\n"
    assert r["out"].startswith(f"view:     {d / 'view.html'} (")
    text = (d / "view.html").read_text()
    # no server, no network: no external script, style, image or fetch
    assert not re.search(r'(src|href)\s*=\s*"(https?:)?//', text)
    assert "fetch(" not in text and "XMLHttpRequest" not in text and "import " not in text
    data = page_json(d / "view.html")
    frames = [read_snapshot(p) for p in list_frames(d)]
    assert len(data["frames"]) == len(frames) == 5
    assert data["color_by"] == "c1" and data["walls_by"] == "tr1"  # the scene's, any case
    assert {"area", "c0", "c1", "cell_type", "neighbours"} <= set(data["quantities"])
    assert data["wall_chems"] == ["tr0", "tr1"]
    for f, t in zip(data["frames"], frames):
        assert f["step"] == t.step and f["rings"] == [list(map(int, c)) for c in t.cells]
        np.testing.assert_allclose(np.reshape(f["nodes"], (-1, 2)), t.pos, atol=1e-4)
        np.testing.assert_allclose(f["values"]["area"], t.areas(), rtol=1e-5)
        np.testing.assert_allclose(f["values"]["c1"], t.chem[:, 1], rtol=1e-5)
        assert len(f["walls"]["tr1"]["amt"]) == len(t.topology.he_cell)
    r = commands[1]
    assert r["rc"] == 2 and r["out"] == "" and r["err"].count("\n") == 1
    assert "unknown wall chemical 'pin_nope'" in r["err"]
    assert not (d.parent / "page.html").exists()
    r = commands[2]
    assert r["rc"] == 2 and r["err"] == (f"jaxleaf: error: {d.parent / 'notrun'}: no snapshots "
                                         f"in {d.parent / 'notrun' / 'frames'}\n")


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian package "
                    "'chromium'); the page's data are checked without it above")
def test_view_in_headless_chromium_slider_hover_colour(run_dir, commands, tmp_path):
    """The page in a real browser: its self-check (view.html#selftest) moves the slider to the
    last frame through the slider's input event, hovers the last cell and switches the colour
    menu; the drawn frame, the hover text and the colours change."""
    d = run_dir[0]
    r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                        f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom",
                        (d / "view.html").as_uri() + "#selftest"],
                       capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="selftest">(.*?)</pre>', r.stdout, re.S)
    assert m and m.group(1), r.stdout[-2000:] + r.stderr[-2000:]
    got = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    last = read_snapshot(list_frames(d)[-1])
    assert got["frames"] == 5
    assert got["first"]["label"].startswith("frame 1/5  step 0 ")
    assert got["last"]["label"].startswith("frame 5/5  step 40 ")
    assert got["last"]["cells"] == last.n_cells and got["changed"] is True
    assert got["last"]["walls"] > 0  # tr1 drawn on the membranes that carry it
    c = last.n_cells - 1
    assert got["hover"].startswith(f"cell {c}   (step 40)")
    area = float(re.search(r"\narea +(\S+)", got["hover"]).group(1))
    assert area == pytest.approx(last.areas()[c], rel=1e-5)
    assert got["recolour"]["changed"] is True


def test_clean_interrupted_render_restores_pictures_and_removes_the_stage(tmp_path):
    """A Ctrl-C inside render_outputs may land before its try (the staging directory stays)
    or between moving the old pictures aside and renaming the new ones in: the cleanup puts the
    old pictures back and removes the stage, and never follows the stage's frames link."""
    from jaxleaf.scene.outputs import clean_interrupted_render

    out = tmp_path / "run"
    (out / "frames").mkdir(parents=True)
    (out / "frames" / "000000.npz").write_bytes(b"x")
    old = out / ".pictures-old-123"
    old.mkdir()
    (old / "000000.png").write_bytes(b"png")
    stage = out / ".render-abc"
    stage.mkdir()
    (stage / "frames").symlink_to((out / "frames").resolve(), target_is_directory=True)
    clean_interrupted_render(out)
    assert (out / "pictures" / "000000.png").read_bytes() == b"png"
    assert not list(out.glob(".render-*")) and not list(out.glob(".pictures-old-*"))
    assert (out / "frames" / "000000.npz").is_file()  # the link was removed, not followed
    # with the new pictures already in place, a leftover old copy is removed
    (out / ".pictures-old-9").mkdir()
    clean_interrupted_render(out)
    assert (out / "pictures" / "000000.png").is_file() and not list(out.glob(".pictures-old-*"))
