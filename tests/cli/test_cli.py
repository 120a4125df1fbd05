"""The jaxleaf command line: run / render / info end to end, errors, overrides, hooks."""

import csv
import io
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from helpers import REPO, live_ctrl_c, process_env

from jaxleaf.cli import main as _cli
from jaxleaf.scene.runner import Progress, run
from jaxleaf.scene.scene import SceneError, load_scene

DEMO = REPO / "configs" / "demo.toml"
#: A tiny, fast scene: 2x2 grid of big cells that divide within a few steps.
TINY = """\
[tissue]
start = "grid"
nx = 2
ny = 2
size = 20.0
sub = 4
[growth]
rel_cell_div_threshold = 1.0
[run]
steps = 6
save_every = 2
seed = 3
[output]
dpi = 40
fps = 5
"""


@pytest.fixture(scope="session")
def cache_env():
    return process_env()


def jaxleaf_cmd(args, env, cwd=REPO, timeout=300):
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=cwd, timeout=timeout)


@pytest.fixture(autouse=True)
def no_cache(monkeypatch):
    """In-process runs must not write the user's compilation cache."""
    monkeypatch.setenv("JAXLEAF_CACHE_DIR", "")


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One in-process CLI run of the tiny scene, shared by the output tests."""
    d = tmp_path_factory.mktemp("tinyrun")
    scene = d / "tiny.toml"
    scene.write_text(TINY)
    out = d / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXLEAF_CACHE_DIR", "")
        code = _cli.main(["run", str(scene), "--out", str(out), "--quiet",
                          "--set", "output.color_by=cell_type", "--seed", "5"])
    assert code == 0
    return out


# ----------------------------------------------------------------------------- end to end


def test_demo_end_to_end_subprocess(tmp_path, cache_env):
    out = tmp_path / "demo"
    r = jaxleaf_cmd(["run", DEMO, "--out", out, "--set", "run.steps=12", "--set",
                     "run.save_every=5"], cache_env)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    # Not a terminal: what the first step does, plain log lines, then where the pictures are.
    assert r.stderr.startswith("step 1: the first step compiles the step programs")
    assert "step 1/12" in r.stderr and "done:" in r.stderr
    assert f"growth:   {out / 'growth.png'}" in r.stdout
    assert f"rendering 4 pictures and the movie into {out / 'pictures'} ..." in r.stderr
    assert f"pictures: {out / 'pictures'}" in r.stdout and "movie.gif" in r.stdout
    frames = sorted(p.name for p in (out / "frames").glob("*.npz"))
    assert frames == ["000000.npz", "000005.npz", "000010.npz", "000012.npz"]
    pics = sorted(p.name for p in (out / "pictures").glob("*.png"))
    assert pics == [f.replace(".npz", ".png") for f in frames]
    assert (out / "movie.gif").stat().st_size > 0
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [int(r["step"]) for r in rows] == list(range(1, 13))
    for col in ("step", "time", "cells", "nodes", "energy", "sweeps", "accept_rate", "wall_s"):
        assert col in rows[0]
    sc = tomllib.loads((out / "scene.toml").read_text())
    assert sc["run"]["steps"] == 12 and sc["run"]["save_every"] == 5
    assert sc["mechanics"]["lambda_length"] == 100.0  # defaults written out
    # the resolved scene re-loads as the same scene
    assert load_scene(out / "scene.toml").data == load_scene(
        DEMO, sets=["run.steps=12", "run.save_every=5"]).data


def test_bad_input_subprocess_one_line_exit_2(tmp_path, cache_env):
    out = tmp_path / "never"
    r = jaxleaf_cmd(["run", DEMO, "--out", out, "--set", "mechanics.lambda_lenght=3"], cache_env)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0] == (f"jaxleaf: error: {DEMO}: --set mechanics.lambda_lenght: unknown key; "
                        "did you mean 'lambda_length'? allowed: " + lines[0].split("allowed: ")[1])
    assert not out.exists()


def test_output_directory_contents(tiny_run):
    out = tiny_run
    names = {p.name for p in out.iterdir()}
    assert {"scene.toml", "summary.csv", "frames", "pictures", "movie.gif"} <= names
    sc = tomllib.loads((out / "scene.toml").read_text())
    assert sc["run"]["seed"] == 5 and sc["output"]["color_by"] == "cell_type"
    frames = sorted(p.name for p in (out / "frames").glob("*.npz"))
    assert frames[0] == "000000.npz" and frames[-1] == "000006.npz"
    from jaxleaf.io.snapshot import read_snapshot

    t = read_snapshot(out / "frames" / "000006.npz")
    assert t.step == 6 and t.n_cells > 4  # the big cells divided
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert len(rows) == 6 and int(rows[-1]["cells"]) == t.n_cells


def test_render_command(tiny_run, capsys):
    assert _cli.main(["render", str(tiny_run), "--color-by", "area", "--no-movie"]) == 0
    out = capsys.readouterr().out
    assert "pictures:" in out and "PNG" in out
    assert len(list((tiny_run / "pictures").glob("*.png"))) == 4


def test_render_command_errors(tiny_run, tmp_path, capsys):
    assert _cli.main(["render", str(tiny_run), "--color-by", "aera"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxleaf: error: ") and "did you mean 'area'" in err
    assert "\n" not in err
    assert _cli.main(["render", str(tmp_path / "nope")]) == 2
    assert "no such run directory" in capsys.readouterr().err


def test_info_command(tiny_run, capsys):
    snap = tiny_run / "frames" / "000006.npz"
    assert _cli.main(["info", str(snap)]) == 0
    out = capsys.readouterr().out
    for k in ("cells", "nodes", "mean_neighbours", "convexity", "isoperimetric_ratio",
              "mean_aspect_ratio", "cell_area_cv"):
        assert k in out
    assert _cli.main(["info", str(tiny_run)]) == 0  # a run directory: its last frame
    assert "000006.npz" in capsys.readouterr().out


def test_info_bad_file(tmp_path, capsys):
    p = tmp_path / "x.npz"
    p.write_bytes(b"garbage")
    assert _cli.main(["info", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"jaxleaf: error: {p}") and "\n" not in err
    assert _cli.main(["info", str(tmp_path / "missing.npz")]) == 2


def test_rerun_into_same_directory_replaces_outputs_with_overwrite(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    assert _cli.main(["run", str(tiny), "--out", str(out), "-q", "--no-pictures"]) == 0
    assert len(list((out / "frames").glob("*.npz"))) == 4
    assert _cli.main(["run", str(tiny), "--out", str(out), "-q", "--no-pictures"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert len(list((out / "frames").glob("*.npz"))) == 4
    res = run(load_scene(tiny, run__steps=1), out=out, progress=False, render=False,
              overwrite=True)
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000000.npz", "000001.npz"]
    assert [p.name for p in res.frames] == ["000000.npz", "000001.npz"]
    assert _cli.main(["run", str(tiny), "--out", str(out), "-q", "--no-pictures", "--overwrite",
                      "--set", "run.steps=2"]) == 0
    assert sorted(p.name for p in (out / "frames").glob("*.npz")) == ["000000.npz", "000002.npz"]
    assert not (out / "pictures").exists()


def _modes(out: Path) -> dict:
    return {str(p.relative_to(out)): (p.is_dir(), p.stat().st_mode & 0o777)
            for p in [out, *out.rglob("*")]}


def test_rerun_refused_without_overwrite_and_outputs_get_the_umask_subprocess(tiny, tmp_path,
                                                                               cache_env):
    """Every file of a run (scene.toml, summary.csv, frames, versions.json, pictures, movie) is
    0o666 & ~umask and every directory 0o777 & ~umask, as any file the user writes (not the
    private 0600 of a temporary file). A finished run is never deleted silently: a second run
    into its directory (here the default runs/<scene>) is refused with one line naming the
    directory and --overwrite."""
    umask = 0o027
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    args = ["sh", "-c", f"umask {umask:03o}; exec \"$@\"", "sh", sys.executable, "-c", code,
            "run", str(tiny), "-q", "--set", "run.steps=2", "--set", "output.movie=true"]
    r = subprocess.run(args, capture_output=True, text=True, env=cache_env, cwd=tmp_path,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "runs" / "tiny"  # the default --out
    modes = _modes(out)
    for name in ("scene.toml", "summary.csv", "versions.json", "frames/000000.npz",
                 "frames/000002.npz", "pictures", "pictures/000002.png", "movie.gif"):
        assert name in modes, sorted(modes)
    want = {True: 0o777 & ~umask, False: 0o666 & ~umask}
    assert {k: m for k, (d, m) in modes.items() if m != want[d]} == {}
    before = {p.name: p.stat().st_mtime_ns for p in out.rglob("*")}
    r = jaxleaf_cmd(["run", tiny, "-q", "--set", "run.steps=4"], cache_env, cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr == (f"jaxleaf: error: {tiny}: --out: runs/tiny already holds a jaxleaf run; "
                        "pass --overwrite to replace it, or choose another --out\n")
    assert {p.name: p.stat().st_mtime_ns for p in out.rglob("*")} == before  # untouched
    # the Python API refuses the same way (overwrite=True replaces: the in-process test above)
    with pytest.raises(SceneError, match="already holds a jaxleaf run"):
        run(load_scene(tiny, run__steps=1), out=out, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in out.rglob("*")} == before


@pytest.mark.parametrize("where", ["file", "proc"])
def test_out_that_cannot_be_created_one_line(tiny, tmp_path, capsys, where):
    """A path under a file, or one the kernel refuses (/proc): one line, exit 2 (through main();
    the real process's one-line exit 2: test_bad_input_subprocess_one_line_exit_2)."""
    if where == "file":
        (tmp_path / "x_file").write_text("")
        out = tmp_path / "x_file" / "sub"
    else:
        out = Path("/proc/nope")
    assert _cli.main(["run", str(tiny), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"jaxleaf: error: {tiny}: --out: cannot create {out}")
    assert not out.exists()


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("args,fragment", [
    (["--set", "run.steps=-1"], "run.steps: must be >= 0"),
    (["--set", "effects.enabled=[\"area\", \"growht\"]"], "did you mean 'growth'"),
    (["--set", "tissue.snapshot=nowhere.npz"], "tissue.snapshot: no such file"),
    (["--set", "mechanics.T=nan"], "mechanics.T: must be finite"),
    (["--set", "nodot=3"], "section.key"),
])
def test_cli_bad_input(tiny, tmp_path, capsys, args, fragment):
    out = tmp_path / "o"
    assert _cli.main(["run", str(tiny), "--out", str(out), "-q", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxleaf: error: {tiny}")
    assert fragment in err
    assert not out.exists()


def test_cli_missing_scene(tmp_path, capsys):
    assert _cli.main(["run", str(tmp_path / "none.toml")]) == 2
    assert "no such scene file" in capsys.readouterr().err


def test_cli_refuses_foreign_directory(tiny, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    assert _cli.main(["run", str(tiny), "--out", str(out), "-q"]) == 2
    assert "not a jaxleaf run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_unknown_subcommand_and_help(capsys):
    assert _cli.main(["frobnicate"]) == 2
    assert _cli.main([]) == 2
    assert "run" in capsys.readouterr().out


# ----------------------------------------------------------------------------- hooks, options


def test_external_subcommand_hook(monkeypatch, tmp_path, capsys):
    mod = tmp_path / "jl_fake_cmd.py"
    mod.write_text("def main(argv):\n    print('GOT', argv)\n    return 3\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(_cli.EXTERNAL, "fake", "jl_fake_cmd:main")
    assert _cli.main(["fake", "a", "--b"]) == 3
    assert "GOT ['a', '--b']" in capsys.readouterr().out


def test_external_subcommand_missing(monkeypatch, capsys):
    monkeypatch.setitem(_cli.EXTERNAL, "fit", "jaxleaf._no_such_module:main")
    assert _cli.main(["fit", "x"]) == 2
    assert "not available" in capsys.readouterr().err


def test_cache_dir_env(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXLEAF_CACHE_DIR", "")
    assert _cli.cache_dir() is None and _cli.enable_compilation_cache() is None
    monkeypatch.setenv("JAXLEAF_CACHE_DIR", str(tmp_path / "c"))
    assert _cli.cache_dir() == tmp_path / "c"
    monkeypatch.delenv("JAXLEAF_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _cli.cache_dir() == tmp_path / "xdg" / "jaxleaf" / "jax"


def test_progress_bar_terminal_and_log():
    class TTY(io.StringIO):
        def isatty(self):
            return True

    rec = {"step": 5, "cells": 7, "nodes": 30, "energy": 1.0, "sweeps": 2}
    s = TTY()
    p = Progress(10, stream=s)
    p.update(rec)
    p.close("done")
    txt = s.getvalue()
    assert "\r[" in txt and "5/10 steps" in txt and "7 cells" in txt and "ETA" in txt
    s = io.StringIO()
    p = Progress(10, stream=s)
    p.update(dict(rec, step=1))
    assert s.getvalue().startswith("step 1/10 cells 7") and "\r" not in s.getvalue()
    s = io.StringIO()
    Progress(10, stream=s, enabled=False).update(rec)
    assert s.getvalue() == ""
    s = io.StringIO()  # a run resumed at step 3 of 6 counts on from there
    p = Progress(3, stream=s, start=3)
    p.update(dict(rec, step=4))
    assert s.getvalue().startswith("step 4/6 cells 7")
    s = TTY()
    Progress(3, stream=s, start=3).update(dict(rec, step=5))
    assert "5/6 steps" in s.getvalue()


def test_eta_counts_max_cells_from_the_growth_so_far():
    """A run stops at run.steps or run.max_cells: 100 steps took 1 -> 8 cells (3 doublings), so
    64 cells (3 more) come after about 100 more steps, not the 900 left of run.steps; the time
    per step is the recent one (the first step also compiled)."""
    s = io.StringIO()
    p = Progress(1000, stream=s, max_cells=64, start_cells=1)
    p.times = [(1, 10.0), (50, 20.0), (100, 30.0)]  # 10 s compiling, then 0.2 s per step
    frac, eta, by_cells = p.estimate(100, 8, 30.0)
    assert by_cells and eta == pytest.approx(100 * 0.2) and frac == pytest.approx(0.5)
    q = Progress(1000, stream=s)  # no max_cells: the steps left
    q.times = list(p.times)
    frac, eta, by_cells = q.estimate(100, 8, 30.0)
    assert not by_cells and eta == pytest.approx(900 * 0.2) and frac == pytest.approx(0.1)
    p.times = [(1, 10.0), (2, 10.5)]  # slow growth: run.steps comes first
    frac, eta, by_cells = p.estimate(2, 1, 10.5)
    assert not by_cells and eta == pytest.approx(998 * 0.5)
    p.update({"step": 3, "cells": 2, "nodes": 9, "energy": 1.0, "sweeps": 1})
    assert "to 64 cells" in s.getvalue().splitlines()[-1]


def test_python_api_run(tiny):
    res = run(load_scene(tiny, run__steps=3), out=None, progress=False)
    assert res.tissue.step == 3 and res.frames == [] and res.out is None
    assert list(res.history["step"]) == [1, 2, 3]
    assert res.history["cells"].dtype.kind == "i" and len(res.history["energy"]) == 3


def test_max_cells_stops_run(tiny):
    res = run(load_scene(tiny, run={"steps": 50, "max_cells": 5}), progress=False)
    assert res.tissue.n_cells >= 5 and res.tissue.step < 50


def test_relaxation_at_max_sweeps_reported_in_summary_and_last_line(tiny):
    """A relaxation stopped by max_sweeps (one sweep cannot bring the sweep's energy change
    above -1e-9) is in summary.csv's hit_cap and in the run's last line."""
    buf = io.StringIO()
    res = run(load_scene(tiny, run__steps=3, mechanics={"max_sweeps": 1,
                                                        "energy_threshold": 1e-9}),
              progress=True, stream=buf)
    assert list(res.history["hit_cap"]) == [True, True, True]
    assert list(res.history["sweeps"]) == [1, 1, 1]
    last = buf.getvalue().strip().splitlines()[-1]
    assert "3 of 3 relaxations stopped at max_sweeps" in last
    res = run(load_scene(tiny, run__steps=3), progress=True, stream=(buf := io.StringIO()))
    assert not any(res.history["hit_cap"]) and "max_sweeps" not in buf.getvalue()


# ----------------------------------------------------------------------------- Ctrl-C, pipes


def _popen(args, env, cwd):
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=live_ctrl_c)


def _wait_for_line(proc, fragment, timeout=120.0):
    """Read proc's stderr until a line contains ``fragment``; return the lines read."""
    import selectors
    import time

    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    lines, end = [], time.monotonic() + timeout
    while time.monotonic() < end:
        if sel.select(timeout=1.0):
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if fragment in line:
                return lines
    proc.kill()
    raise AssertionError(f"{fragment!r} not seen in {lines}")


def test_ctrl_c_anywhere_one_line_exit_130_subprocess(tmp_path, cache_env):
    """A KeyboardInterrupt in any subcommand (here: info blocked reading a FIFO) ends with one
    line and status 130, no traceback: main() handles it for every command."""
    import signal
    import time

    fifo = tmp_path / "slow.npz"
    os.mkfifo(fifo)
    p = _popen(["info", fifo], cache_env, tmp_path)
    end = time.monotonic() + 120
    while True:  # a non-blocking writer can open the FIFO once the reader has it open
        try:
            w = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            break
        except OSError:
            assert p.poll() is None and time.monotonic() < end, p.communicate()
            time.sleep(0.05)
    time.sleep(0.3)  # now blocked reading the first bytes
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=180)  # a loaded machine (4 agents on 2 cores) took 64 s
    os.close(w)
    assert p.returncode == 130, err
    assert err == "jaxleaf: interrupted\n" and out == ""


def test_closed_stdout_no_traceback_subprocess(tiny_run, cache_env):
    """``jaxleaf info DIR | head -1``: the reader goes away; no BrokenPipeError traceback."""
    p = _popen(["info", tiny_run], cache_env, tiny_run.parent)
    p.stdout.close()  # the reader is gone before anything is written
    err = p.stderr.read()
    p.wait(timeout=60)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert p.returncode == 141 and err == ""


def test_ctrl_c_while_rendering_says_the_run_is_complete_subprocess(tiny, tmp_path, cache_env):
    """Ctrl-C after the simulation finished (while the pictures are drawn): the run is complete,
    so no 'resume' advice; how to draw the pictures instead."""
    import signal

    out = tmp_path / "out"
    # dpi 150: rendering the 9 pictures takes a few seconds, so the signal sent on "done:"
    # arrives while they are drawn even on a loaded machine
    p = _popen(["run", tiny, "--out", out, "--set", "run.steps=8", "--set", "run.save_every=1",
                "--set", "output.dpi=150"], cache_env, tmp_path)
    lines = _wait_for_line(p, "done:")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    err = "".join(lines) + err
    assert p.returncode == 130, err
    assert "Traceback" not in err and "resume" not in err, err
    last = err.strip().splitlines()[-1]
    assert last == (f"jaxleaf: error: {out}: interrupted while rendering pictures; the "
                    f"simulation is complete (step 8, frames in {out / 'frames'}); draw them "
                    f"with: jaxleaf render {out}")
    assert len(list((out / "frames").glob("*.npz"))) == 9
    assert not list(out.glob(".render-*"))  # the staging directory is cleaned up


# ----------------------------------------------------------------------------- silent traps


SCREEN_FILE = REPO / "configs" / "screen_margin.toml"
FIT_FILE = REPO / "configs" / "fit_morphogen.toml"


TRAPS = [
    (["run", DEMO, "--set", "chemistry.model=morphogen"],
     f"{DEMO}: --set chemistry.model: effect 'chemistry' is not enabled (effects.enabled = "
     "['area', 'wall_springs', 'growth', 'division', 'yielding']), so this would do nothing; "
     "add it to effects.enabled"),
    (["run", DEMO, "--set", "tissue.leafml=configs/leaves/auxin_growth.xml.gz"],
     f"{DEMO}: --set tissue.leafml: no such file: {{cwd}}/configs/leaves/auxin_growth.xml.gz"),
    (["run", SCREEN_FILE], f"{SCREEN_FILE}: this is a screen file, not a scene (it has a "
     f"[screen] section); run it with: jaxleaf screen {SCREEN_FILE}"),
    (["run", DEMO, "--set", "growth.cell_expansion_rate=-1"],
     f"{DEMO}: --set growth.cell_expansion_rate: must be >= 0, got -1"),
    (["run", FIT_FILE], f"{FIT_FILE}: this is a fit file, not a scene (it has a [fit] section); "
     f"run it with: jaxleaf fit {FIT_FILE}"),
    (["screen", DEMO], f"{DEMO}: this is a scene file, not a screen (no [screen] section); run "
     f"it with: jaxleaf run {DEMO}"),
]


@pytest.mark.parametrize("args,want", TRAPS[1:2])
def test_silent_traps_are_one_line_errors_subprocess(tmp_path, cache_env, args, want):
    """A --set path is relative to the process's working directory (here: not the repository):
    one line, exit 2, nothing written. The other traps: the in-process test below."""
    r = jaxleaf_cmd([*args, "--out", tmp_path / "o"], cache_env, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"jaxleaf: error: {want.format(cwd=tmp_path)}\n" and r.stdout == ""
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,want", TRAPS)
def test_silent_traps_in_process(tmp_path, monkeypatch, capsys, args, want):
    """All of them through main() here (a JAX start each is too slow for the subprocess)."""
    monkeypatch.chdir(tmp_path)
    assert _cli.main([*map(str, args), "--out", str(tmp_path / "o")]) == 2
    cap = capsys.readouterr()
    assert cap.err == f"jaxleaf: error: {want.format(cwd=tmp_path)}\n" and cap.out == ""
    assert not (tmp_path / "o").exists()


def test_set_path_relative_to_cwd_and_moved_run_resumes_subprocess(tiny, tmp_path, cache_env):
    """``--set tissue.leafml=REL`` is relative to the working directory; the run folder copies
    the leaf and names it relative to itself, records versions, and still resumes after being
    moved (the original leaf deleted)."""
    import json
    import shutil

    src = REPO / "configs" / "leaves" / "auxin_growth.xml.gz"
    (tmp_path / "mine").mkdir()
    shutil.copy(src, tmp_path / "mine" / "leaf.xml.gz")
    r = jaxleaf_cmd(["run", tiny, "--out", "run1", "-q", "--no-pictures", "--set", "run.steps=1",
                     "--set", "tissue.leafml=mine/leaf.xml.gz"], cache_env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    sc = tomllib.loads((tmp_path / "run1" / "scene.toml").read_text())
    assert sc["tissue"] == {"leafml": "input/leaf.xml.gz"}
    assert (tmp_path / "run1" / "input" / "leaf.xml.gz").read_bytes() == src.read_bytes()
    v = json.loads((tmp_path / "run1" / "versions.json").read_text())
    import jax

    assert v["jax"] == jax.__version__ and v["jaxleaf"] == _cli.version()
    assert v["python"] == ".".join(map(str, sys.version_info[:3]))
    assert v["backend"] == "cpu" and v["device"] and "diffrax" in v
    (tmp_path / "moved").mkdir()
    (tmp_path / "run1").rename(tmp_path / "moved" / "run1")
    shutil.rmtree(tmp_path / "mine")
    r = jaxleaf_cmd(["run", "--resume", "moved/run1", "--no-pictures", "--set",
                     "run.steps=2"], cache_env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "step 2/2 cells" in r.stderr and "step 1/1" not in r.stderr  # the run's step numbers
    out = tmp_path / "moved" / "run1"
    assert sorted(p.name for p in (out / "frames").glob("*.npz")) == [
        "000000.npz", "000001.npz", "000002.npz"]
    assert tomllib.loads((out / "scene.toml").read_text())["tissue"] == {
        "leafml": "input/leaf.xml.gz"}
    v2 = json.loads((out / "versions.json").read_text())
    assert v2["command"] == v["command"] and v2["resumed"][0]["from_step"] == 1


def test_version_and_help(capsys):
    """In this process (the real process's exit statuses and one-line errors are covered by the
    other *_subprocess tests; a JAX start each is the cost of the default tier)."""
    assert _cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"jaxleaf {_cli.version()}\n"
    assert _cli.main(["--help"]) == 0
    listed = [ln.split()[0] for ln in capsys.readouterr().out.splitlines()
              if ln.startswith("    ")]
    assert listed == ["run", "render", "info", "convert", "fit", "screen", "view"]
