"""Runs that lose nothing: atomic outputs, SIGKILL/SIGINT and ``jaxleaf run --resume``.

A run killed at any moment leaves only complete files; resuming it from its last checkpoint gives
final snapshots bit-identical to an uninterrupted run with the same seed (mechanics, and chemistry
with dilution by growth); Ctrl-C stops after writing a checkpoint; unreadable snapshots are one
clear line and exit status 2.
"""

import csv
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import REPO, live_ctrl_c, process_env

from jaxleaf.cli import main as _cli
from jaxleaf.io.snapshot import read_snapshot, write_snapshot
from jaxleaf.scene.runner import ResumeError, list_frames, render_outputs, resume, run
from jaxleaf.scene.scene import load_scene

#: Tutorial 1B from one cell: slow enough to be killed mid-run (at least 200 sweeps a step: the
#: device loop runs the 48 steps of the plain scene in ~0.2 s, too fast for a signal sent after
#: the first frames), small enough for the default tier.
GROW = """\
[tissue]
start = "one_cell"
[effects]
enabled = ["area", "wall_springs", "growth", "division", "yielding"]
[mechanics]
min_sweeps = 200
[growth]
cell_expansion_rate = 20.0
[run]
steps = {steps}
save_every = 4
seed = 7
[output]
pictures = false
"""
STEPS = 48

#: Morphogen (Fig. 3 type) with growth, divisions and dilution: chemistry carries host state
#: (the areas of the last solve) that a checkpoint must restore.
CHEM = {
    "tissue": {"start": "grid", "nx": 2, "ny": 2, "size": 12.0, "sub": 2},
    "effects": {"enabled": ["area", "wall_springs", "growth", "division", "yielding",
                            "chemistry"]},
    "chemistry": {"model": "morphogen", "rd_dt": 2.0},
    "model": {"D": [0.05], "leaf_tip_source": 1.0, "aux_breakdown": 0.05, "theta1": 0.05,
              "theta2": 0.01, "cell_expansion_rate": 30.0, "rel_cell_div_threshold": 1.02},
    "run": {"steps": 16, "save_every": 3, "seed": 3},
    "output": {"pictures": False},
}


@pytest.fixture(autouse=True)
def no_cache(monkeypatch):
    monkeypatch.setenv("JAXLEAF_CACHE_DIR", "")


@pytest.fixture(scope="module")
def env():
    return process_env()


@pytest.fixture(scope="module")
def grow_scene(tmp_path_factory):
    p = tmp_path_factory.mktemp("scene") / "grow.toml"
    p.write_text(GROW.format(steps=STEPS))
    return p


@pytest.fixture(scope="module")
def reference(grow_scene, tmp_path_factory):
    """The uninterrupted run (in-process)."""
    out = tmp_path_factory.mktemp("ref") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXLEAF_CACHE_DIR", "")
        res = run(load_scene(grow_scene), out=out, progress=False)
    assert res.tissue.step == STEPS and not res.interrupted
    return out


def start_run(scene, out, env):
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, "run", str(scene), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=REPO, preexec_fn=live_ctrl_c)


def wait_for_frames(proc, out, n, timeout=240):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if len(list_frames(out)) >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"run ended before {n} frames: {proc.stderr.read()}")
        time.sleep(0.01)
    proc.kill()
    pytest.fail("no frames appeared")


def snapshot_arrays(p):
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def assert_same_snapshot(a, b):
    za, zb = snapshot_arrays(a), snapshot_arrays(b)
    assert sorted(za) == sorted(zb)
    for k in za:
        assert za[k].dtype == zb[k].dtype, k
        assert np.array_equal(za[k], zb[k]), f"{k} differs between {a} and {b}"


def summary_rows(out):
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


def assert_same_run(out, ref, extra_frames=0):
    """Same frames, bit-identical snapshots, same summary (apart from wall-clock columns).
    ``extra_frames``: checkpoints ``out`` may have on top (written when it was interrupted)."""
    fa, fb = {p.name: p for p in list_frames(out)}, {p.name: p for p in list_frames(ref)}
    assert set(fb) <= set(fa) and len(fa) - len(fb) == extra_frames, (sorted(fa), sorted(fb))
    assert max(fa) == max(fb)
    for name in fb:
        assert_same_snapshot(fa[name], fb[name])
    ra, rb = summary_rows(out), summary_rows(ref)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k != "wall_s"} == {
            k: v for k, v in y.items() if k != "wall_s"}


def assert_only_complete_files(out):
    """Every visible file is complete: snapshots read, summary rows are whole and contiguous."""
    for p in list_frames(out):
        read_snapshot(p, with_extra=True)
    rows = summary_rows(out)
    cols = rows[0].keys() if rows else []
    for r in rows:
        assert None not in r.values() and all(r[c] != "" for c in ("step", "energy")), r
    assert [int(r["step"]) for r in rows] == list(range(1, len(rows) + 1))
    assert "step" in cols or not rows


# ----------------------------------------------------------------------------- SIGKILL


def test_sigkill_then_resume_is_bit_identical(grow_scene, reference, tmp_path, env):
    out = tmp_path / "killed"
    proc = start_run(grow_scene, out, env)
    wait_for_frames(proc, out, 4)  # steps 0, 4, 8, 12 on disk
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    last = list_frames(out)[-1]
    killed_at = read_snapshot(last).step
    assert 12 <= killed_at < STEPS, "the run must be killed mid-way"
    assert_only_complete_files(out)
    # Resume in a fresh process, as a user would.
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, "run", "--resume", str(out), "-q"],
                       capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"resumed:  from step {killed_at} to step {STEPS}" in r.stdout
    assert_same_run(out, reference)
    assert not [p for p in out.rglob(".*")], "temporaries left behind"


def test_resume_of_a_finished_run_does_nothing_and_can_extend(reference, tmp_path, grow_scene):
    out = tmp_path / "done"
    shutil.copytree(reference, out)
    res = resume(out, progress=False)
    assert res.tissue.step == STEPS and res.resumed_from == STEPS
    assert_same_run(out, reference)
    assert list(res.history["step"]) == list(range(1, STEPS + 1))
    # Extending: resume with more steps == one run of that many steps.
    res = resume(out, progress=False, sets=[f"run.steps={STEPS + 6}"])
    assert res.tissue.step == STEPS + 6
    longer = tmp_path / "longer"
    run(load_scene(grow_scene, run__steps=STEPS + 6), out=longer, progress=False)
    assert_same_run(out, longer)


# ----------------------------------------------------------------------------- SIGINT


def test_sigint_stops_cleanly_with_a_checkpoint(grow_scene, reference, tmp_path, env):
    out = tmp_path / "ctrl-c"
    proc = start_run(grow_scene, out, env)
    wait_for_frames(proc, out, 2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert f"resume with: jaxleaf run --resume {out}" in stderr
    rows = summary_rows(out)
    last = list_frames(out)[-1]
    stopped = read_snapshot(last).step
    assert int(rows[-1]["step"]) == stopped < STEPS  # the checkpoint is the last step run
    assert_only_complete_files(out)
    res = resume(out, progress=False)
    assert res.resumed_from == stopped and res.tissue.step == STEPS
    assert_same_run(out, reference, extra_frames=int(stopped % 4 != 0))


# ----------------------------------------------------------------------------- chemistry


def test_chemistry_run_resumes_bit_identically(tmp_path):
    """Resume in the middle of a growing chemistry run (dilution reference areas, source cell,
    divisions) equals the uninterrupted run."""
    full = tmp_path / "full"
    res = run(load_scene(CHEM), out=full, progress=False)
    assert res.tissue.n_cells > 4, "the scene must divide for the test to mean something"
    part = tmp_path / "part"
    run(load_scene(CHEM, run__steps=7), out=part, progress=False)  # stops at step 7
    assert read_snapshot(list_frames(part)[-1]).step == 7
    res2 = resume(part, progress=False, sets=["run.steps=16"])
    assert res2.resumed_from == 7
    assert_same_run(part, full, extra_frames=1)  # + the step-7 checkpoint


def test_float32_run_resumes_bit_identically(tmp_path, grow_scene):
    full = tmp_path / "full"
    run(load_scene(grow_scene, run={"steps": 12, "dtype": "float32"}), out=full, progress=False)
    part = tmp_path / "part"
    run(load_scene(grow_scene, run={"steps": 6, "dtype": "float32"}), out=part, progress=False)
    resume(part, progress=False, sets=["run.steps=12"])
    assert_same_run(part, full, extra_frames=1)


# ----------------------------------------------------------------------------- errors


def test_truncated_or_corrupt_checkpoint_is_one_line_exit_2(reference, tmp_path, capsys):
    out = tmp_path / "broken"
    shutil.copytree(reference, out)
    last = list_frames(out)[-1]
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2])  # truncated
    assert _cli.main(["run", "--resume", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxleaf: error: {last}")
    assert "truncated or corrupt" in err and "remove it" in err
    with pytest.raises(ResumeError):
        resume(out, progress=False)
    # info and render on the same file: one line, exit 2, no traceback
    assert _cli.main(["info", str(last)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(last) in err
    assert _cli.main(["render", str(out), "--no-movie"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(last) in err and ".render-" not in err
    last.write_bytes(b"\x00" * 100)  # garbage
    assert _cli.main(["info", str(last)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    # Removing the broken checkpoint resumes from the one before, still bit-identically.
    last.unlink()
    assert _cli.main(["run", "--resume", str(out), "-q"]) == 0
    capsys.readouterr()
    assert_same_run(out, reference)


@pytest.mark.parametrize("args,fragment", [
    (["--set", "mechanics.T=2.0"], "cannot change on --resume"),
    (["--seed", "3"], "--seed cannot be given with --resume"),
    (["--out", "x"], "--out cannot be given with --resume"),
])
def test_resume_refuses_changes_to_the_dynamics(reference, tmp_path, capsys, args, fragment):
    out = tmp_path / "r"
    shutil.copytree(reference, out)
    assert _cli.main(["run", "--resume", str(out), "-q", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err


def test_resume_errors_for_what_is_not_a_resumable_run(tmp_path, capsys, grow_scene, reference):
    assert _cli.main(["run", "--resume", str(tmp_path / "nowhere")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    (tmp_path / "plain").mkdir()
    assert _cli.main(["run", "--resume", str(tmp_path / "plain")]) == 2
    assert "no scene.toml" in capsys.readouterr().err
    assert _cli.main(["run", str(grow_scene), "--resume", str(reference)]) == 2
    assert "SCENE cannot be given" in capsys.readouterr().err
    assert _cli.main(["run"]) == 2
    assert "give a SCENE" in capsys.readouterr().err
    # A snapshot without resume information (e.g. written by hand or an older jaxleaf).
    old = tmp_path / "old"
    shutil.copytree(reference, old)
    last = list_frames(old)[-1]
    write_snapshot(last, read_snapshot(last))
    assert _cli.main(["run", "--resume", str(old)]) == 2
    err = capsys.readouterr().err
    assert "no resume information" in err and err.count("\n") == 1
    # Checkpoint seed differs from the scene's (scene.toml edited by hand).
    shutil.rmtree(old)
    shutil.copytree(reference, old)
    (old / "scene.toml").write_text((old / "scene.toml").read_text().replace("seed = 7",
                                                                             "seed = 8"))
    assert _cli.main(["run", "--resume", str(old)]) == 2
    assert "seed 7" in capsys.readouterr().err


# ----------------------------------------------------------------------------- atomic outputs


def test_failed_render_leaves_previous_pictures_intact(reference, tmp_path, monkeypatch):
    out = tmp_path / "pics"
    shutil.copytree(reference, out)
    pngs, movies = render_outputs(out, dpi=30, movie=True)
    # one picture per frame, then the growth curve
    assert len(pngs) == len(list_frames(out)) + 1 and (out / "movie.gif").is_file()
    assert pngs[-1] == out / "growth.png" and pngs[-1].is_file()
    before = {p.name: p.read_bytes() for p in (out / "pictures").iterdir()}
    gif = (out / "movie.gif").read_bytes()
    from jaxleaf.io import render as _render

    real = _render.render

    def flaky(t, *a, **kw):  # writes some pictures, then dies mid-render
        if t.step >= 8:
            raise RuntimeError("disk on fire")
        return real(t, *a, **kw)

    monkeypatch.setattr(_render, "render", flaky)
    with pytest.raises(RuntimeError):
        render_outputs(out, color_by="cell_type", dpi=30)
    assert {p.name: p.read_bytes() for p in (out / "pictures").iterdir()} == before
    assert (out / "movie.gif").read_bytes() == gif
    assert not [p for p in out.rglob(".*")], "staging directory left behind"


def test_run_writes_no_partial_files_and_cleans_stale_temporaries(tmp_path, grow_scene):
    out = tmp_path / "clean"
    run(load_scene(grow_scene, run__steps=5), out=out, progress=False)
    # Leftovers of a killed run: a staging directory and half-written temporaries.
    (out / ".render-abc").mkdir()
    (out / ".summary.csv.x.tmp").write_text("step,ti")
    (out / "frames" / ".000008.npz.y.tmp").write_bytes(b"PK\x03")
    resume(out, progress=False, sets=["run.steps=6"])
    assert not [p for p in out.rglob(".*")]
    assert_only_complete_files(out)
    run(load_scene(grow_scene, run__steps=2), out=out, progress=False, render=True,
        overwrite=True)
    assert not [p for p in out.rglob(".*")]
    assert sorted(p.name for p in (out / "pictures").iterdir()) == ["000000.png", "000002.png"]
