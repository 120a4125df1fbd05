"""Bit-for-bit regression of whole runs (issue #18): refactoring must not change behaviour.

A short Fig. 2A run (growth, division, yielding, Metropolis relaxation from one cell) and a short
Fig. 4 run (the venation chemistry on VirtualLeaf's 293-cell leaf) go through the public API and
their final states are compared with ``np.array_equal`` (no tolerance) against the reference
files in ``tests/data/bitwise/``, written by ``tests/data/bitwise/make_reference.py`` (its
docstring names the commit that produced them). A change that is meant to change results must
regenerate them and say so.
"""

import importlib.util

import numpy as np
import pytest
from helpers import DATA as TEST_DATA

DATA = TEST_DATA / "bitwise"


def _make_reference():
    spec = importlib.util.spec_from_file_location("_bitwise_make_reference",
                                                  DATA / "make_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MR = _make_reference()


def differences(ref: dict, got: dict) -> list:
    """One line per array of ``ref``/``got`` that is missing, of another shape or dtype, or has
    different values (with the first differing index and both values)."""
    out = []
    for k in sorted(set(ref) | set(got)):
        if k not in got:
            out.append(f"{k}: missing from the run's state")
            continue
        if k not in ref:
            out.append(f"{k}: not in the reference file")
            continue
        a, b = np.asarray(ref[k]), np.asarray(got[k])
        if a.shape != b.shape or a.dtype != b.dtype:
            out.append(f"{k}: reference {a.dtype}{list(a.shape)}, run {b.dtype}{list(b.shape)}")
        elif not np.array_equal(a, b):
            bad = np.argwhere(a != b) if a.ndim else np.zeros((1, 0), int)
            i = tuple(bad[0])
            extra = ""
            if a.dtype.kind == "f":
                extra = f", max |diff| {float(np.max(np.abs(a - b))):.3g}"
            out.append(f"{k}: {len(bad)} of {a.size} values differ; first at "
                       f"{[int(j) for j in i]}: reference {a[i].item()!r}, run "
                       f"{b[i].item()!r}{extra}")
    return out


@pytest.mark.parametrize("name", sorted(MR.RUNS))
def test_run_is_bit_identical_to_reference(name):
    with np.load(DATA / f"{name}.npz") as f:
        ref = {k: f[k] for k in f.files}
    got = MR.final_state(MR.run_scene(name))
    if "cell_wall_stiffness" not in ref:
        # the references predate the per-cell wall stiffness field: it must be its default 1
        ws = got.pop("cell_wall_stiffness")
        assert ws.dtype == np.float64 and np.array_equal(ws, np.ones_like(ws)), ws
    diff = differences(ref, got)
    assert not diff, (f"{name} ({MR.RUNS[name][0]}, sets {MR.RUNS[name][1]}) differs from "
                      f"{DATA / (name + '.npz')}:\n  " + "\n  ".join(diff))


def test_differences_reports_what_differs():
    """The comparison itself: equal states give nothing; one changed bit of a float, a changed
    shape and a missing array are each named."""
    ref = {"pos": np.array([[0.0, 1.0], [2.0, 3.0]]), "step": np.int64(3),
           "ring_nodes": np.arange(4)}
    assert differences(ref, {k: np.copy(v) for k, v in ref.items()}) == []
    got = {k: np.copy(v) for k, v in ref.items()}
    got["pos"][1, 0] = np.nextafter(2.0, 3.0)
    got["ring_nodes"] = np.arange(5)
    del got["step"]
    d = differences(ref, got)
    assert len(d) == 3
    assert d[0].startswith("pos: 1 of 4 values differ; first at [1, 0]")
    assert d[1].startswith("ring_nodes: reference int64[4], run int64[5]")
    assert d[2] == "step: missing from the run's state"
