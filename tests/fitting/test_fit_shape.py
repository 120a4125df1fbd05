"""Fitting mechanical parameters to cell shapes (jaxleaf.fitting.shape, issue #20): recovery of
lambda_length and rel_perimeter_stiffness from noisy areas and aspect ratios, through the polished
equilibrium, with the chemistry fits' solver, convergence test and standard errors."""

import csv
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from helpers import REPO, live_ctrl_c

import jaxleaf as jl
from jaxleaf.fitting import FitError, fit_shape, read_shape_data, synthetic_shape_columns

_CODE = "import sys; from jaxleaf.cli.main import main; sys.exit(main(sys.argv[1:]))"


def jaxleaf_process(args, cwd=REPO, timeout=300, popen=False):
    """The real ``jaxleaf`` command in a subprocess (no compilation cache written)."""
    env = dict(os.environ, JAXLEAF_CACHE_DIR="")
    cmd = [sys.executable, "-c", _CODE, *map(str, args)]
    if popen:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=env, cwd=cwd, preexec_fn=live_ctrl_c)
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd,
                          timeout=timeout)
TRUE = np.array([100.0, 2.0])  # lambda_length, rel_perimeter_stiffness
NAMES = ["lambda_length", "rel_perimeter_stiffness"]
HAM = ("area", "wall_springs")


def _relaxed_tissue(seed=3):
    """A 36-cell random tissue relaxed by Metropolis at the true parameters."""
    t = jl.random_tissue(seed, 30)
    ham = jl.Hamiltonian.from_names(HAM)
    p = jl.MechParams(lambda_length=TRUE[0], rel_perimeter_stiffness=TRUE[1])
    s, _ = jl.relax(jl.pack(t, headroom=1.0), ham, p, jax.random.PRNGKey(0), 2000)
    jl.unpack_into(s.data, t)
    return t, ham, p


@pytest.mark.slow  # ~65 s under load (compiling); recovery over 10 seeds is in the slow tier too
def test_small_shape_fit_recovers_from_a_factor_3_start():
    """36 cells, 2 % noise on areas and aspect ratios with a sigma column: Levenberg-Marquardt
    from (3x, 1/3x) the truth converges; both parameters within 4 reported standard errors of the
    truth; chi-square per degree of freedom plausible; outputs name the observables."""
    t, ham, p = _relaxed_tissue()
    cols = synthetic_shape_columns(t, p, ["area", "aspect_ratio"], ham=ham, noise=0.02,
                                   sigma=True, seed=1)
    start = jl.MechParams(lambda_length=3 * TRUE[0], rel_perimeter_stiffness=TRUE[1] / 3)
    r = fit_shape(t, cols, NAMES, mech=start, ham=ham)[0]
    assert r.stopped == "converged" and r.ok and r.solver == "lm", r.convergence
    z = np.abs(r.values - TRUE) / r.uncertainty.stderr
    assert np.all(z < 4), (r.values, r.uncertainty.stderr)
    assert r.uncertainty.sigma_given and r.uncertainty.chi2_check() == ""
    assert r.chem_names == ("area", "aspect_ratio") and r.quantity == "observable"


def test_shape_data_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("cell,observable,value\n0,volume,3.0\n")
    with pytest.raises(FitError, match="unknown observable 'volume'; allowed: area"):
        read_shape_data(bad)
    bad.write_text("cell,what,value\n0,area,3.0\n")
    with pytest.raises(FitError, match="unknown column 'what'"):
        read_shape_data(bad)
    t, ham, p = _tissue_only()
    with pytest.raises(FitError, match="unknown parameter 'T' for a shape fit"):
        fit_shape(t, {"cell": [0], "observable": ["area"], "value": [1.0]}, ["T"])
    with pytest.raises(FitError, match="cell 99 does not exist"):
        fit_shape(t, {"cell": [99], "observable": ["area"], "value": [1.0]}, ["lambda_length"])


def _tissue_only():
    return jl.random_tissue(3, 4), None, None


@pytest.mark.slow
def test_shipped_shape_fit_recovery_over_10_noise_seeds():
    """The shipped 219-cell tissue (configs/fit_shape.toml), 10 data sets of 2 % noise on areas
    and aspect ratios (seeds 100-109, not the shipped file's): every fit from the config's
    factor-3 start converges, and both parameters are within 4 standard errors of the truth."""
    from jaxleaf.fitting.config import _shape_inputs, load_fit

    cfg = load_fit(REPO / "configs" / "fit_shape.toml")
    tissue, mech, ham = _shape_inputs(cfg)
    truth = jl.MechParams(lambda_length=TRUE[0], rel_perimeter_stiffness=TRUE[1])
    z = []
    for seed in range(100, 110):
        cols = synthetic_shape_columns(tissue, truth, ["area", "aspect_ratio"], ham=ham,
                                       noise=0.02, sigma=True, seed=seed)
        r = fit_shape(tissue, cols, NAMES, mech=mech, ham=ham)[0]
        assert r.stopped == "converged" and r.ok, (seed, r.convergence)
        z.append(np.abs(r.values - TRUE) / r.uncertainty.stderr)
    z = np.asarray(z)
    assert np.all(z < 4), z


@pytest.mark.slow
def test_cli_shape_fit_of_the_shipped_config(tmp_path):
    """`jaxleaf fit configs/fit_shape.toml` in a real process: exit 0, converged, the truth
    within 4 standard errors, predictions.csv names the observables."""
    out = tmp_path / "fit"
    p = jaxleaf_process(["fit", REPO / "configs" / "fit_shape.toml", "--out", out, "--quiet"],
                        timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "stopped: converged" in p.stdout
    with open(out / "params.csv") as fh:
        rows = {r["name"]: r for r in csv.DictReader(fh)}
    for k, v in zip(NAMES, TRUE):
        assert abs(float(rows[k]["value"]) - v) < 4 * float(rows[k]["stderr"]), rows[k]
    head = (out / "predictions.csv").read_text().splitlines()[0]
    assert head == "time,cell,observable,observed,predicted"
