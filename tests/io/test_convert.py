"""``jaxleaf convert``: LeafML <-> snapshot round trips through the CLI, exports, clean errors."""

import csv
import gzip
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, SHARED

from jaxleaf import read_leafml, read_snapshot
from jaxleaf.cli import main as _cli
from jaxleaf.io.convert import main
from jaxleaf.io.snapshot import tissue_diff

SHIPPED = sorted((REPO / "configs" / "leaves").glob("*.xml.gz"))
SHARED_LEAVES = SHARED / "virtualleaf-leaves"
needs_shared = pytest.mark.skipif(
    not SHARED_LEAVES.is_dir(), reason=f"{SHARED_LEAVES} not found (VirtualLeaf's leaf files "
    "are not beside this checkout)")
REAL = ["auxin_growth.xml", "meinhardt_init.xml", "lateralRoot.xml"]


def convert(capsys, *args):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def read(path):
    p = Path(path)
    if p.suffix == ".npz":
        return read_snapshot(p)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_leafml(p)


def round_trip(capsys, tmp_path, src):
    """LeafML -> npz -> LeafML (.xml) -> npz -> LeafML (.xml.gz): nothing changes anywhere."""
    orig = read(src)
    chain = [tmp_path / "a.npz", tmp_path / "b.xml", tmp_path / "c.npz", tmp_path / "d.xml.gz"]
    prev = src
    for nxt in chain:
        rc, out, err = convert(capsys, prev, nxt)
        assert rc == 0, err
        assert f"wrote {nxt}" in out
        assert tissue_diff(orig, read(nxt)) == [], (prev, nxt)
        prev = nxt
    assert gzip.decompress((tmp_path / "d.xml.gz").read_bytes()).lstrip().startswith(b"<?xml")
    return orig


def test_shipped_leaves_exist():
    names = {p.name for p in SHIPPED}
    assert {"tutorial3_init.xml.gz", "meinhardt_init.xml.gz", "auxin_growth.xml.gz"} <= names


@pytest.mark.parametrize("src", SHIPPED, ids=lambda p: p.name)
def test_round_trip_shipped_leaf(capsys, tmp_path, src):
    t = round_trip(capsys, tmp_path, src)
    assert t.n_cells == read_leafml(src).n_cells >= 1  # tutorial1_init.xml is one cell


@needs_shared
@pytest.mark.parametrize("name", REAL)
def test_round_trip_real_leaf(capsys, tmp_path, name):
    round_trip(capsys, tmp_path, SHARED_LEAVES / name)


@needs_shared
def test_leafml_to_leafml_keeps_parameters_and_wall_types(capsys, tmp_path):
    src = SHARED_LEAVES / "auxin_growth.xml"
    rc, _, err = convert(capsys, src, tmp_path / "x.xml")
    assert rc == 0, err
    t0, p0 = read_leafml(src, with_params=True)
    t1, p1 = read_leafml(tmp_path / "x.xml", with_params=True)
    assert p1 == p0 and p0["leaf_tip_source"] == 1e-4
    assert t1.wall_type == t0.wall_type and len(t0.wall_type) == 4  # the aux_source walls
    assert tissue_diff(t0, t1) == []


def test_snapshot_to_snapshot_is_exact(capsys, tmp_path):
    rc, _, _ = convert(capsys, SHIPPED[0], tmp_path / "a.npz")
    assert rc == 0
    rc, _, _ = convert(capsys, tmp_path / "a.npz", tmp_path / "b.npz")
    assert rc == 0
    a, b = read_snapshot(tmp_path / "a.npz"), read_snapshot(tmp_path / "b.npz")
    assert tissue_diff(a, b) == []


def test_exports_vtu_and_csv(capsys, tmp_path):
    src = REPO / "configs" / "leaves" / "meinhardt_init.xml.gz"
    t = read(src)
    rc, out, err = convert(capsys, src, tmp_path / "cells.vtu", "--cells-csv",
                           tmp_path / "cells.csv", "--walls-csv", tmp_path / "walls.csv",
                           "--walls-vtu", tmp_path / "walls.vtu")
    assert rc == 0, err
    for name in ("cells.vtu", "cells.csv", "walls.csv", "walls.vtu"):
        assert (tmp_path / name).stat().st_size > 0
        assert f"wrote {tmp_path / name}" in out
    import meshio

    m = meshio.read(tmp_path / "cells.vtu")
    assert sum(len(b.data) for b in m.cells) == t.n_cells
    assert np.allclose(m.points[:, :2], t.pos)
    rows = list(csv.DictReader(open(tmp_path / "cells.csv")))
    assert len(rows) == t.n_cells
    walls = list(csv.DictReader(open(tmp_path / "walls.csv")))
    assert len(walls) == len(t.topology.wall_keys)
    # CSV only, no OUT
    rc, _, err = convert(capsys, src, "--cells-csv", tmp_path / "only.csv")
    assert rc == 0, err and (tmp_path / "only.csv").is_file()


def test_run_directory_input(capsys, tmp_path):
    from jaxleaf import one_cell, write_snapshot

    d = tmp_path / "run"
    (d / "frames").mkdir(parents=True)
    t = one_cell()
    write_snapshot(d / "frames" / "000000.npz", t)
    t.step = 7
    write_snapshot(d / "frames" / "000007.npz", t)
    rc, _, err = convert(capsys, d, tmp_path / "last.xml")
    assert rc == 0, err
    assert read(tmp_path / "last.xml").n_cells == 1


def test_dispatch_through_jaxleaf_main(capsys, tmp_path):
    rc = _cli.main(["convert", str(SHIPPED[0]), str(tmp_path / "x.npz"), "-q"])
    out, err = capsys.readouterr()
    assert rc == 0 and out == "" and err == ""
    assert (tmp_path / "x.npz").is_file()


def _bad_inputs(tmp_path):
    (tmp_path / "bad.xml").write_text("<leaf><nodes>")
    (tmp_path / "notleaf.xml").write_text("<?xml version='1.0'?><html/>")
    (tmp_path / "empty.xml.gz").write_bytes(gzip.compress(b""))
    (tmp_path / "trunc.npz").write_bytes(b"PK\x03\x04garbage")
    np.savez(tmp_path / "other.npz", x=np.arange(3))
    (tmp_path / "data.txt").write_text("hello")
    return ["bad.xml", "notleaf.xml", "empty.xml.gz", "trunc.npz", "other.npz", "data.txt",
            "missing.npz"]


@pytest.mark.parametrize("out_name", ["out.npz", "out.xml", "out.vtu"])
def test_bad_input_one_line_exit_2_nothing_written(capsys, tmp_path, out_name):
    for name in _bad_inputs(tmp_path):
        before = sorted(p.name for p in tmp_path.iterdir())
        rc, out, err = convert(capsys, tmp_path / name, tmp_path / out_name, "--cells-csv",
                               tmp_path / "c.csv")
        assert rc == 2, name
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f"jaxleaf: error: {tmp_path / name}: "), lines[0]
        assert "Traceback" not in err and out == ""
        assert sorted(p.name for p in tmp_path.iterdir()) == before, name  # nothing written


@pytest.mark.parametrize("args, where, what", [
    (["{src}", "{tmp}/x.foo"], "{tmp}/x.foo", "unknown output format"),
    (["{src}", "{tmp}/x"], "{tmp}/x", "unknown output format"),
    (["{src}", "{tmp}/nodir/x.npz"], "{tmp}/nodir/x.npz", "does not exist"),
    (["{src}", "{tmp}"], "{tmp}", "is a directory"),
    (["{src}"], "{src}", "nothing to write"),
    (["{src}", "{tmp}/x.npz", "--walls-vtu", "{tmp}/w.csv"], "{tmp}/w.csv", "needs a .vtu"),
    (["{src}", "{tmp}/x.npz", "--cells-csv", "{tmp}/x.npz"], "{tmp}/x.npz", "same file"),
    (["{tmp}/x.vtu", "{tmp}/y.npz"], "{tmp}/x.vtu", "output format only"),
])
def test_bad_arguments(capsys, tmp_path, args, where, what):
    src = SHIPPED[0]
    (tmp_path / "x.vtu").write_text("<VTKFile/>")
    fill = {"src": src, "tmp": tmp_path}
    before = sorted(p.name for p in tmp_path.iterdir())
    rc, out, err = convert(capsys, *[a.format(**fill) for a in args])
    assert rc == 2
    assert err.startswith(f"jaxleaf: error: {where.format(**fill)}: ") and what in err, err
    assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_usage_errors_exit_2(capsys):
    assert main([]) == 2
    assert "usage: jaxleaf convert" in capsys.readouterr().err
    assert main(["--help"]) == 0


def test_failed_write_leaves_no_partial_file(capsys, tmp_path, monkeypatch):
    """A writer failing half-way (after another output was written) leaves no output at all."""
    from jaxleaf.io import export as _export

    def boom(path, tissue):
        Path(path).write_text("partial")
        raise OSError("disk full")

    monkeypatch.setattr(_export, "write_wall_csv", boom)
    rc, out, err = convert(capsys, SHIPPED[0], tmp_path / "a.npz", "--walls-csv",
                           tmp_path / "w.csv")
    assert rc == 2 and "disk full" in err and err.startswith(f"jaxleaf: error: {tmp_path}/w.csv")
    assert list(tmp_path.iterdir()) == []


def test_written_files_have_normal_permissions(capsys, tmp_path):
    import os
    import stat

    rc, _, _ = convert(capsys, SHIPPED[0], tmp_path / "a.npz")
    assert rc == 0
    mode = stat.S_IMODE((tmp_path / "a.npz").stat().st_mode)
    um = os.umask(0)
    os.umask(um)
    assert mode == 0o666 & ~um
