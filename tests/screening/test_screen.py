"""Parameter screens (jaxleaf.screening, ``jaxleaf screen``): sampling, bad files, a local run,
resume, the Dask path (same table), a failing member (the screen notebook: test_notebooks.py)."""

import csv
import io
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, live_ctrl_c

from jaxleaf.screening.run import screen
from jaxleaf.screening.spec import ScreenError, load_screen

SCENE = """
[tissue]
start = "one_cell"
[effects]
enabled = ["area", "wall_springs", "growth", "division", "yielding"]
[mechanics]
max_sweeps = 200
[growth]
cell_expansion_rate = 40.0
[run]
steps = 6
[output]
pictures = false
"""

SCREEN = """
[screen]
scene = "scene.toml"
seeds = [1, 2]
batch_size = 2
[parameters]
"mechanics.rel_perimeter_stiffness" = [1.0, 2.0]
[metrics]
builtin = ["cells", "tissue_area", "convexity"]
user = ["mymetrics:nodes"]
"""

METRICS = "def nodes(tissue):\n    return {'n_nodes': tissue.n_nodes}\n"


@pytest.fixture
def files(tmp_path):
    (tmp_path / "scene.toml").write_text(SCENE)
    (tmp_path / "mymetrics.py").write_text(METRICS)
    (tmp_path / "screen.toml").write_text(SCREEN)
    return tmp_path


def read_csv(p):
    with open(p) as f:
        return list(csv.DictReader(f))


def test_sampling(files):
    s = files / "s.toml"
    s.write_text('[screen]\nscene = "scene.toml"\nmethod = "lhs"\nn = 8\nseeds = 2\n'
                 '[parameters]\n"growth.cell_expansion_rate" = { min = 1.0, max = 9.0 }\n'
                 '"mechanics.T" = { min = 0.1, max = 10.0, scale = "log" }\n')
    spec = load_screen(s)
    pts = spec.points()
    assert len(pts) == 8 and len(spec.members()) == 16
    rate = np.array([dict(p)["growth.cell_expansion_rate"] for p in pts])
    # Latin hypercube: one point in each of the 8 strata
    assert sorted(((rate - 1.0) / 8.0 * 8).astype(int).tolist()) == list(range(8))
    T = np.array([dict(p)["mechanics.T"] for p in pts])
    assert T.min() >= 0.1 and T.max() <= 10.0
    assert load_screen(s).points() == pts  # sample_seed: reproducible
    g = load_screen(files / "screen.toml")
    assert [m.seed for m in g.members()] == [1, 2, 1, 2]
    assert [len(b) for b in g.batches(g.members())] == [2, 2]


BAD = [
    ("[screen]\nmethod = 'grid'\n", "screen.scene: required"),
    ("[screen]\nscene = 'nope.toml'\n", "screen.scene: no such scene file"),
    ("[screen]\nscene = 'scene.toml'\nmethod = 'sobol'\n", "screen.method: 'sobol' is not allowed"),
    ("[screen]\nscene = 'scene.toml'\nbatch = 3\n", "screen.batch: unknown key"),
    ("[screen]\nscene = 'scene.toml'\n[params]\n",
     "params: unknown section; did you mean 'parameters'?"),
    ("[screen]\nscene = 'scene.toml'\n[parameters]\n'mechanics.T' = {min = 1.0}\n",
     "parameters.mechanics.T: a range needs max"),
    ("[screen]\nscene = 'scene.toml'\n[parameters]\n'mechanics.T' = {min = 1.0, max = 2.0}\n",
     "parameters.mechanics.T.n: a grid over a range needs n"),
    ("[screen]\nscene = 'scene.toml'\n[parameters]\n'mechanics.T' = [-1.0, 1.0]\n",
     "parameters.mechanics.T: value -1.0: mechanics.T: must be >= 0"),
    ("[screen]\nscene = 'scene.toml'\n[parameters]\n'mechanics.Tx' = [1.0]\n",
     "parameters.mechanics.Tx: value 1.0: mechanics.Tx: unknown key"),
    ("[screen]\nscene = 'scene.toml'\nmethod = 'random'\n", "screen.n: method 'random' needs n"),
    ("[screen]\nscene = 'scene.toml'\nseeds = []\n", "screen.seeds: expected a non-empty list"),
    ("[screen]\nscene = 'scene.toml'\n[metrics]\nbuiltin = ['area']\n",
     "metrics.builtin: unknown metric 'area'"),
    ("[screen]\nscene = 'scene.toml'\n[metrics]\nuser = ['nomodule_xyz:f']\n",
     "metrics.user: 'nomodule_xyz:f': cannot import module"),
    ("[screen\n", "not valid TOML"),
]


@pytest.mark.parametrize("text,msg", BAD)
def test_bad_screen_one_line_error(files, text, msg):
    p = files / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScreenError) as e:
        load_screen(p)
    assert isinstance(e.value, ValueError)
    assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value)
    assert msg in str(e.value)


def test_cli_bad_screen_exit_2(files, capsys):
    from jaxleaf.cli.main import main

    p = files / "bad.toml"
    p.write_text(BAD[2][0])
    assert main(["screen", str(p), "--out", str(files / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"jaxleaf: error: {p}: screen.method: 'sobol' is not allowed; allowed: " \
                  "grid, random, lhs"
    assert not (files / "o").exists()


def test_cli_export_switch(files, capsys, monkeypatch):
    """``JAXLEAF_EXPORT`` other than 0/1: one line, exit 2, nothing written; ``--no-export-cache``
    sets it to 0 for the process and its local workers (before the screen file is read)."""
    from jaxleaf.cli.main import main

    monkeypatch.setenv("JAXLEAF_EXPORT", "maybe")
    assert main(["screen", str(files / "screen.toml"), "--out", str(files / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["jaxleaf: error: JAXLEAF_EXPORT='maybe': allowed: 0 (exported grow loops "
                   "off) or 1 (on, the default)"]
    assert not (files / "o").exists()
    p = files / "bad.toml"
    p.write_text(BAD[2][0])
    assert main(["screen", str(p), "--out", str(files / "o"), "--no-export-cache"]) == 2
    assert os.environ["JAXLEAF_EXPORT"] == "0" and not (files / "o").exists()


_HOST_DEVICES = r"""
import json, os
import jaxleaf, jaxleaf.cli.main, jaxleaf.screening.cli
from jax._src import xla_bridge
started_at_import = bool(xla_bridge._backends)
from jaxleaf.screening.devices import use_host_devices
n = use_host_devices(2)
import jax
print(json.dumps({"import": started_at_import, "n": n, "devices": len(jax.devices()),
                  "again": use_host_devices(2), "flags": os.environ.get("XLA_FLAGS", "")}))
"""


@pytest.mark.parametrize("preset", [None, "--xla_force_host_platform_device_count=3"])
def test_use_host_devices(preset, tmp_path, monkeypatch):
    """Importing jaxleaf (and its CLI) starts no JAX backend, so ``jaxleaf screen`` can still ask
    XLA for one CPU device per core; a device count the user set is left alone, and once the
    backend runs nothing changes (returns 0). In a subprocess: the device count is fixed at
    start-up."""
    import json
    import subprocess
    import sys

    import jax

    from jaxleaf.screening.devices import use_host_devices

    jax.devices()  # this process's backend runs: too late to change anything
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert use_host_devices(2) == 0 and "XLA_FLAGS" not in os.environ
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if preset:
        env["XLA_FLAGS"] = preset
    script = tmp_path / "hd.py"
    script.write_text(_HOST_DEVICES)
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["import"] is False
    assert out["again"] == 0
    if preset:
        assert out["n"] == 0 and out["devices"] == 3 and out["flags"] == preset
    else:
        assert out["n"] == 2 and out["devices"] == 2


def test_local_workers_parsing():
    from jaxleaf.screening.devices import local_workers

    assert local_workers("local:3") == 3
    assert local_workers("local") == local_workers("local:") >= 1
    assert local_workers("localhost:8786") is None  # an address, not a local cluster
    assert local_workers("tcp://10.0.0.1:8786") is None
    for bad in ("local:0", "local:two", "local:-1"):
        with pytest.raises(ValueError, match="allowed: local, local:N"):
            local_workers(bad)


@pytest.mark.parametrize("sched", ["local:0", "local:two"])
def test_cli_bad_scheduler_exit_2(files, capsys, sched):
    from jaxleaf.cli.main import main

    assert main(["screen", str(files / "screen.toml"), "--out", str(files / "o"),
                 "--scheduler", sched]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"jaxleaf: error: --scheduler: {sched!r}: ")
    assert "local:N" in err[0]
    assert not (files / "o").exists()


#: ``jaxleaf screen`` twice in one process (a JAX start each costs the default tier): the
#: arguments of each call separated by "--next"; its status and the device count printed.
_CLI_DEVICES = (
    "import sys\n"
    "from jaxleaf.cli.main import main\n"
    "import jax\n"
    "calls = [[]]\n"
    "for a in sys.argv[1:]:\n"
    "    if a == '--next':\n"
    "        calls.append([])\n"
    "    else:\n"
    "        calls[-1].append(a)\n"
    "for argv in calls:\n"
    "    rc = main(argv)\n"
    "    print('RC', rc, 'DEVICES', len(jax.devices()), flush=True)\n")


@pytest.mark.slow  # default tier under 10 min (~11 s); make test-slow runs both
@pytest.mark.parametrize("names", [("screen.toml",), ("screen.toml", "chem_screen.toml")])
def test_cli_process_over_host_devices_same_table(files, names):
    """``jaxleaf screen`` as its own process asks XLA for one CPU device per core and shards each
    batch over them (``map``: one ``lax.map`` per device): the table equals the one this
    process (one device) writes, growth screen and (slow tier; chemistry-only screens run in
    this process in the default tier) chemistry-only screen alike."""
    import subprocess
    import sys

    from jaxleaf.screening.devices import _usable_cores

    chem_scene = ('[tissue]\nstart = "grid"\nnx = 3\nny = 3\n[effects]\nenabled = '
                  '["chemistry"]\n[chemistry]\nmodel = "venation"\nrd_dt = 10.0\n'
                  '[model]\nleaf_tip_source = 0.1\n[run]\nsteps = 3\n')
    (files / "chem.toml").write_text(chem_scene)
    (files / "chem_screen.toml").write_text(
        '[screen]\nscene = "chem.toml"\nseeds = [1]\n[parameters]\n'
        '"model.transport" = [0.01, 0.02, 0.04]\n[metrics]\nbuiltin = ["chem_max"]\n')
    script = files / "cli.py"
    script.write_text(_CLI_DEVICES)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", JAXLEAF_CACHE_DIR="")
    args = []
    for name in names:
        args += ["--next"] * bool(args) + ["screen", str(files / name), "--out",
                                           str(files / f"cli_{name}"), "--quiet", "--no-plot"]
    r = subprocess.run([sys.executable, str(script), *args], env=env, capture_output=True,
                       text=True, timeout=600, cwd=files)
    assert r.returncode == 0, r.stderr[-2000:]
    status = [ln.split() for ln in r.stdout.splitlines() if ln.startswith("RC ")]
    assert [x[1] for x in status] == ["0"] * len(names), r.stdout + r.stderr[-2000:]
    for x in status:
        assert int(x[3]) == max(len(_usable_cores()), 1) or len(_usable_cores()) < 2
    for name in names:
        screen(files / name, out=files / f"here_{name}", progress=False, plot=False)
        a = read_csv(files / f"cli_{name}" / "results.csv")
        b = read_csv(files / f"here_{name}" / "results.csv")
        assert len(a) == len(b) > 0 and [r["status"] for r in a] == ["ok"] * len(a)
        for ra, rb in zip(a, b):
            assert ra.keys() == rb.keys()
            for k in ra:
                if k == "wall_s":
                    continue
                try:
                    assert float(ra[k]) == pytest.approx(float(rb[k]), rel=1e-9, abs=1e-12), k
                except ValueError:
                    assert ra[k] == rb[k], k


def test_default_batch_size_splits_over_workers(files):
    """No ``batch_size`` in the screen file: 32 here, at most ceil(members / workers) on Dask,
    within the static-settings grouping; a given batch_size (file or override) is kept."""
    given = load_screen(files / "screen.toml")
    assert given.batch_size_given and given.batch_size == 2
    assert [given.batch_size_for(4, w) for w in (None, 1, 2, 8)] == [2, 2, 2, 2]
    assert load_screen(files / "screen.toml", batch_size=3).batch_size_for(4, 4) == 3
    (files / "auto.toml").write_text(
        SCREEN.replace("batch_size = 2\n", "").replace("seeds = [1, 2]", "seeds = [1, 2, 3]")
        .replace("[1.0, 2.0]\n", '[1.0, 2.0]\n"mechanics.max_sweeps" = [100, 200]\n'))
    auto = load_screen(files / "auto.toml")
    assert not auto.batch_size_given and auto.batch_size == 32
    members = auto.members()
    assert len(members) == 12  # stiffness x max_sweeps x seeds; max_sweeps alternates by 3
    assert [auto.batch_size_for(12, w) for w in (None, 1, 2, 3, 5, 64)] == [32, 32, 6, 4, 3, 1]
    idx = [[m.index for m in b] for b in auto.batches(members, auto.batch_size_for(12, 2))]
    assert idx == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]  # the static groups, at most 6
    idx = [[m.index for m in b] for b in auto.batches(members, auto.batch_size_for(12, 5))]
    assert idx == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]
    idx = [[m.index for m in b] for b in auto.batches(members[:6], auto.batch_size_for(6, 3))]
    assert idx == [[0, 1], [2], [3, 4], [5]]
    assert len(auto.batches(members)) == 4  # no workers: batch_size 32, the static groups


@pytest.mark.slow  # 16-30 s: moved out of the default tier to keep it under 10 minutes
def test_screen_resume_and_dask_same_table(files):
    out = files / "out"
    res = screen(files / "screen.toml", out=out, progress=False)
    assert res.ran == 4 and res.skipped == 0
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["ok"] * 4
    assert {"mechanics.rel_perimeter_stiffness", "seed", "cells", "convexity", "n_nodes"} <= set(
        rows[0])
    assert (out / "plot.png").stat().st_size > 0
    assert len(list((out / "members").glob("*.json"))) == 4
    # resume: nothing to do; then only a removed member runs again
    again = screen(files / "screen.toml", out=out, progress=False)
    assert again.ran == 0 and again.skipped == 4
    (out / "members" / "000002.json").unlink()
    again = screen(files / "screen.toml", out=out, progress=False)
    assert again.ran == 1 and again.skipped == 3
    assert read_csv(out / "results.csv") == rows
    # Dask (two workers on loopback): same batches, same table
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        d = screen(files / "screen.toml", out=files / "dask", scheduler=client, progress=False)
        # without batch_size: split over the two workers (batches of 2, as batch_size = 2)
        (files / "auto.toml").write_text(SCREEN.replace("batch_size = 2\n", ""))
        msg = io.StringIO()
        a = screen(files / "auto.toml", out=files / "auto", scheduler=client, stream=msg,
                   plot=False)
        from jaxleaf.screening.workers import worker_count

        assert worker_count(client) == 2
    assert d.ran == 4
    assert read_csv(files / "dask" / "results.csv") == rows
    assert a.ran == 4 and "in 2 batch(es) of up to 2;" in msg.getvalue(), msg.getvalue()
    assert read_csv(files / "auto" / "results.csv") == rows
    # a different screen into the same directory is refused
    (files / "screen.toml").write_text(SCREEN.replace("[1, 2]", "[3]"))
    with pytest.raises(ScreenError, match="different screen"):
        screen(files / "screen.toml", out=out, progress=False)


CHEM_SCENE = """
[tissue]
start = "grid"
nx = 3
ny = 3
[effects]
enabled = ["chemistry"]
[chemistry]
model = "venation"
rd_dt = 10.0
max_steps = 64
[model]
leaf_tip_source = 0.1
[run]
steps = 2
"""


def test_chemistry_screen_failed_member_reported(files):
    (files / "chem.toml").write_text(CHEM_SCENE)
    (files / "cs.toml").write_text('[screen]\nscene = "chem.toml"\n'
                                   '[parameters]\n"model.D" = [[0.01, 0.0], [1e7, 0.0], '
                                   '[0.1, 0.0]]\n')
    res = screen(files / "cs.toml", out=files / "co", progress=False)
    st = [r["status"] for r in res.rows]
    assert st[0] == "ok" and st[2] == "ok"
    assert st[1].startswith("failed: ChemistryError:") and "maximum number" in st[1]
    assert res.rows[0]["auxin_max"] > 0 and np.isfinite(res.rows[2]["pin_mean"])
    rows = read_csv(files / "co" / "results.csv")
    assert rows[1]["auxin_max"] == ""  # no metrics for a failed member
    # the one-solve chemistry path agrees with the stepwise engine to solver tolerance
    import jaxleaf

    sim = jaxleaf.load_scene(files / "chem.toml", **{"model.D": [0.01, 0.0]}).simulation()
    sim.run(2)
    np.testing.assert_allclose(res.rows[0]["auxin_max"], sim.tissue.chem[:, 0].max(), rtol=1e-4)


def test_parquet_table_matches_csv(files):
    """With pyarrow installed (it is in the test extras) the table is also written as Parquet:
    the same rows and columns as the CSV, typed, a failed member's metrics null."""
    pq = pytest.importorskip("pyarrow.parquet")
    (files / "chem.toml").write_text(CHEM_SCENE)
    (files / "cs.toml").write_text('[screen]\nscene = "chem.toml"\n'
                                   '[parameters]\n"model.D" = [[0.01, 0.0], [1e7, 0.0]]\n')
    res = screen(files / "cs.toml", out=files / "po", progress=False)
    rows = read_csv(files / "po" / "results.csv")
    tab = pq.read_table(files / "po" / "results.parquet").to_pylist()
    assert len(tab) == len(rows) == 2 and list(tab[0]) == list(rows[0])
    assert [r["status"] for r in tab] == [r["status"] for r in res.rows]
    assert tab[0]["auxin_max"] == pytest.approx(res.rows[0]["auxin_max"], rel=1e-15)
    assert tab[1]["auxin_max"] is None and tab[1]["status"].startswith("failed")
    assert not list((files / "po").glob(".*tmp"))  # no temporary left behind


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two cores")
@pytest.mark.parametrize("pin", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_local_workers_pinned_to_distinct_cores(pin, tmp_path):
    """``local:2`` starts two worker processes; pinned, each may run on one core, a different one
    (benchmarks/README.md: measured faster); unpinned, each keeps this process's cores. Both use
    the given persistent compilation cache."""
    from jaxleaf.screening.devices import _usable_cores
    from jaxleaf.screening.workers import _client_for, cache_setting

    mine = sorted(os.sched_getaffinity(0))
    client, cluster = _client_for("local:2", pin=pin, cache_dir=str(tmp_path))
    try:
        got = client.run(_usable_cores)
        caches = client.run(cache_setting)
    finally:
        client.close()
        cluster.close()
    assert sorted(caches.values()) == [str(tmp_path)] * 2
    cores = sorted(got.values())
    assert len(cores) == 2
    if pin:
        assert all(len(c) == 1 and set(c) <= set(mine) for c in cores)
        assert cores[0] != cores[1]
    else:
        assert cores == [mine, mine]


# ------------------------------------------------------------------ Turing onset (analytic)
def _turing_sigma_max(DH, n, DA=0.2, size=10.0, c=0.2, mu=0.1, nu=0.1, rho0=0.01, c0=0.1):
    """Largest growth rate of a non-uniform perturbation of the homogeneous steady state of the
    Turing model (jaxleaf.models.Turing) on an n x n grid of square cells of side ``size`` with a
    no-flux outside. Physical convention: cell i gains D (c_j - c_i) L / area_i from each
    neighbour, i.e. D / size times the graph Laplacian, whose eigenvalues on the grid are
    4 sin^2(p pi / 2n) + 4 sin^2(q pi / 2n). Returns (sigma_max, steady state)."""
    A = (c * nu / c0 + rho0) / mu
    H = c0 * A * A / nu
    J = np.array([[2 * c * A / H - mu, -c * A * A / H**2], [2 * c0 * A, -nu]])
    p = np.arange(n)
    lam = (4 * np.sin(p[:, None] * np.pi / (2 * n)) ** 2
           + 4 * np.sin(p[None, :] * np.pi / (2 * n)) ** 2).ravel()[1:]  # drop the uniform mode
    sig = max(np.linalg.eigvals(J - (lv / size) * np.diag([DA, DH])).real.max() for lv in lam)
    return sig, (A, H)


def test_chemistry_screen_finds_the_analytic_turing_onset(tmp_path):
    """A chemistry-only screen over the inhibitor's diffusion (a vector parameter, two end times
    in one screen) against linear stability: just below the onset the perturbation decays, just
    above it grows, at the analytic rates (the max - min spread of a mix of modes approaches the
    fastest rate slowly: within 9 % measured, 20 % allowed)."""
    n = 16
    lo, hi = 1.0, 2.0  # bisection for the onset D_H (sigma_max = 0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _turing_sigma_max(mid, n)[0] < 0 else (lo, mid)
    crit = 0.5 * (lo + hi)
    assert 6.8 < crit / 0.2 < 7.0  # the continuum threshold d_c = 6.92 on a fine enough grid
    below, above = 0.85 * crit, 1.15 * crit
    (A, H) = _turing_sigma_max(below, n)[1]
    (tmp_path / "screen.toml").write_text(f"""
[screen]
scene = "{REPO / 'configs' / 'turing.toml'}"
seeds = [1]
[set]
"tissue.nx" = {n}
"tissue.ny" = {n}
"model.initval" = [{A!r}, {H!r}]
"chemistry.rd_dt" = 100.0
[parameters]
"model.D" = [[0.2, {below!r}], [0.2, {above!r}]]
"run.steps" = [3, 5]
[metrics]
builtin = ["chem_spread"]
""")
    res = screen(tmp_path / "screen.toml", out=None, progress=False, plot=False)
    assert [r["status"] for r in res.rows] == ["ok"] * 4
    assert len(load_screen(REPO / "configs" / "screen_turing.toml").members()) == 11  # shipped
    spread = {(r["model.D"][1], r["run.steps"]): r["A_spread"] for r in res.rows}
    for DH in (below, above):
        rate = np.log(spread[DH, 5] / spread[DH, 3]) / 200.0
        sigma = _turing_sigma_max(DH, n)[0]
        assert np.sign(rate) == np.sign(sigma), (DH, rate, sigma)
        assert abs(rate - sigma) < 0.2 * abs(sigma), (DH, rate, sigma)


GRID_SCENE = """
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
[output]
pictures = false
"""


@pytest.mark.slow  # 16-30 s: moved out of the default tier to keep it under 10 minutes
def test_cli_set_ctrl_c_resume_and_stopped_column(tmp_path, monkeypatch):
    """``jaxleaf screen --set``: scene overrides for every member. Ctrl-C after the first member
    finished: one line saying what is kept, status 130, no traceback; the same command then
    continues. The ``stopped`` column says which members stopped at run.max_cells and which after
    run.steps, with a warning since they differ. Another --set into the same directory is
    refused, a bad --set key is blamed on --set."""
    import selectors
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "scene.toml").write_text(GRID_SCENE)
    (tmp_path / "s.toml").write_text(
        '[screen]\nscene = "scene.toml"\nseeds = [1, 2, 3]\nbatch_size = 1\n[parameters]\n'
        '"growth.rel_cell_div_threshold" = [1.0, 10.0]\n[metrics]\nbuiltin = ["cells"]\n')
    code = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"
    env = dict(os.environ, JAXLEAF_CACHE_DIR=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    args = [sys.executable, "-c", code, "screen", "s.toml", "--out", "out", "--no-plot",
            "--set", "run.steps=3", "--set", "run.max_cells=5"]
    out = tmp_path / "out"
    p = subprocess.Popen(args, cwd=tmp_path, env=env, text=True, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, preexec_fn=live_ctrl_c)
    sel = selectors.DefaultSelector()
    sel.register(p.stderr, selectors.EVENT_READ)
    seen, end = "", time.monotonic() + 300
    while "1/6 members" not in seen and time.monotonic() < end and p.poll() is None:
        if sel.select(timeout=1.0):
            seen += p.stderr.readline()
    assert "jaxleaf screen: 6 to run (0 done already) in 6 batch(es) of up to 1" in seen, seen
    assert "1/6 members" in seen, seen
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    kept = len(list((out / "members").glob("*.json")))
    assert 1 <= kept < 6
    assert err.strip().splitlines()[-1] == (
        f"jaxleaf: interrupted; {kept} finished member(s) kept in {Path('out') / 'members'}; "
        "rerun the same command to continue")
    r = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"members:  6 ({6 - kept} run, {kept} already done, 6 ok)" in r.stdout
    rows = read_csv(out / "results.csv")
    assert [r["stopped"] for r in rows] == ["max_cells"] * 3 + ["steps"] * 3
    for row in rows:  # max_cells: 5 or more cells, at most 3 steps; steps: all 3, fewer cells
        n, k = int(row["cells"]), int(row["steps"])
        assert (n >= 5 and k <= 3) if row["stopped"] == "max_cells" else (n < 5 and k == 3), row
    assert ("jaxleaf screen: warning: members stopped for different reasons (3 at "
            "run.max_cells, 3 after run.steps)") in r.stderr
    from jaxleaf.io.atomic import file_mode

    for f in ("results.csv", "screen.toml", "members/000000.json"):  # the umask, not 0600
        assert (out / f).stat().st_mode & 0o777 == file_mode(), f
    # the same checks in this process (each CLI call costs a JAX start)
    monkeypatch.chdir(tmp_path)  # the file name as the CLI gave it
    spec = load_screen("s.toml", sets=["run.steps=4", "run.max_cells=5"])
    with pytest.raises(ScreenError, match=r"different screen \(file or --set\)"):
        screen(spec, out=out, progress=False)
    with pytest.raises(ScreenError) as ei:
        load_screen("s.toml", sets=["run.stpes=4"])
    assert str(ei.value) == ("s.toml: --set run.stpes: unknown key; did you mean 'steps'? "
                             "allowed: dtype, max_cells, save_every, seed, steps")


@pytest.mark.slow
def test_shipped_screen_margin_members_all_stop_at_max_cells(tmp_path):
    """configs/screen_margin.toml compares like with like: every member stops at run.max_cells
    (64 cells), none at the run.steps limit. Run here: the members of the slowest growth rate
    (the grid's minimum; cells grow faster at every higher rate), all stiffnesses and seeds."""
    import tomllib

    shipped = REPO / "configs" / "screen_margin.toml"
    raw = tomllib.loads(shipped.read_text())
    rate = raw["parameters"]["growth.cell_expansion_rate"]
    text = shipped.read_text().replace(
        '"growth.cell_expansion_rate" = { min = 2.0, max = 8.0, n = 4 }',
        f'"growth.cell_expansion_rate" = [{rate["min"]!r}]')
    text = text.replace('scene = "fig2a_stiff_margin.toml"',
                        f'scene = "{REPO / "configs" / "fig2a_stiff_margin.toml"}"')
    assert text.count(f"[{rate['min']!r}]") == 1
    (tmp_path / "slowest.toml").write_text(text)
    res = screen(tmp_path / "slowest.toml", out=None, progress=False, plot=False)
    assert len(res.rows) == 2 * len(raw["parameters"]["mechanics.rel_perimeter_stiffness"])
    assert [r["stopped"] for r in res.rows] == ["max_cells"] * len(res.rows), [
        (r["status"], r["cells"], r["steps"]) for r in res.rows]
    assert all(r["cells"] >= 64 for r in res.rows)
