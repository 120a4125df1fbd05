import dataclasses
import os

import numpy as np
import pytest
from helpers import DATA as TEST_DATA

from jaxleaf.io.snapshot import (
    RUN_FIELDS,
    STORED_FIELDS,
    SnapshotError,
    read_snapshot,
    tissue_diff,
    write_snapshot,
)
from jaxleaf.tissue.construct import grid, hex_tissue, one_cell, random_tissue
from jaxleaf.tissue.tissue import WALL_SINK, WALL_SOURCE, Tissue, junction_nodes


def _decorate(t: Tissue, seed: int) -> Tissue:
    """Give a tissue chemicals, transporters on some walls, wall types, extra fields, odd floats."""
    rng = np.random.default_rng(seed)
    C = t.n_cells
    t = Tissue(
        pos=t.pos + rng.normal(0, 1e-7, t.pos.shape),  # full-precision bits
        cells=t.cells,
        node_fixed=rng.random(t.n_nodes) < 0.2,
        node_sam=rng.random(t.n_nodes) < 0.1,
        cell={**t.cell, "cell_type": rng.integers(0, 3, C).astype(np.int32),
              "stiffness": rng.random(C), "source": (rng.random(C) < 0.3).astype(np.int32)},
        chem=rng.random((C, 2)),
        chem_names=("auxin", "pin"),
        wall_chem_names=("pin",),
        base_area=123.456789,
        time=17.25,
        step=42,
        colour=rng.integers(0, 4, t.n_nodes).astype(np.int32),
    )
    keys = t.topology.wall_keys
    for i, k in enumerate(keys):
        if i % 2 == 0:
            t.wall_state[k] = rng.random((2, 1))
        if k[1] < 0 and i % 3 == 0:
            t.wall_type[k] = WALL_SOURCE
        elif i % 5 == 0:
            t.wall_type[k] = WALL_SINK
    return t


TISSUES = {
    "one_cell": lambda: one_cell(),
    "grid": lambda: grid(3, 2, sub=2),
    "hex": lambda: hex_tissue(4, 3),
    "random": lambda: random_tissue(seed=3, n=20),
}


@pytest.mark.parametrize("name", sorted(TISSUES))
def test_round_trip_exact(tmp_path, name):
    t = _decorate(TISSUES[name](), seed=len(name))
    p = write_snapshot(tmp_path / "s.npz", t, extra={"key": np.array([1, 2], np.uint32), "n": 7})
    back, extra = read_snapshot(p, with_extra=True)
    assert tissue_diff(t, back) == []
    assert back.pos.tobytes() == t.pos.tobytes()
    assert back.cell["source"].dtype == np.int32 and back.cell["stiffness"].dtype == np.float64
    assert extra["key"].dtype == np.uint32 and extra["key"].tolist() == [1, 2]
    assert int(extra["n"]) == 7
    back.validate()
    # Readable with numpy alone, with the documented names.
    with np.load(p, allow_pickle=False) as z:
        assert z["nodes"].shape == (t.n_nodes, 2)
        assert z["cell_offsets"][-1] == len(z["cell_nodes"])
        assert z["wall_chem"].shape == (len(t.topology.wall_keys), 2, 1)
        assert z["chem_names"].tolist() == ["auxin", "pin"]
        assert np.array_equal(z["node_boundary"], t.topology.node_boundary)
        assert np.array_equal(z["cell_target_area"], t.cell["target_area"])
        assert np.array_equal(z["cell_type"], t.cell["cell_type"]) and "cell_stiffness" in z


def test_wall_state_keys_and_types_preserved(tmp_path):
    t = _decorate(grid(2, 2), 0)
    back = read_snapshot(write_snapshot(tmp_path / "a.npz", t))
    assert set(back.wall_state) == set(t.wall_state)  # absent walls stay absent
    assert back.wall_type == t.wall_type
    assert all(np.array_equal(back.wall_state[k], v) for k, v in t.wall_state.items())


def test_stored_fields_cover_tissue():
    fields = {f.name for f in dataclasses.fields(Tissue) if not f.name.startswith("_")}
    known = STORED_FIELDS | RUN_FIELDS
    assert fields <= known, f"snapshots do not store Tissue fields {fields - known}"
    assert not STORED_FIELDS & RUN_FIELDS


def test_atomic_write_leaves_no_temp(tmp_path):
    t = grid(2, 2)
    for _ in range(3):
        write_snapshot(tmp_path / "s.npz", t)
    assert os.listdir(tmp_path) == ["s.npz"]


def test_failed_write_keeps_old_file(tmp_path):
    p = tmp_path / "s.npz"
    write_snapshot(p, grid(2, 2))
    before = p.read_bytes()
    with pytest.raises(TypeError):
        write_snapshot(p, grid(3, 3), extra={"bad": {"not": "an array"}})
    assert p.read_bytes() == before and os.listdir(tmp_path) == ["s.npz"]


def test_truncated_file(tmp_path):
    p = write_snapshot(tmp_path / "s.npz", _decorate(hex_tissue(3, 3), 1))
    data = p.read_bytes()
    for cut in (len(data) // 2, len(data) - 30, 10):
        q = tmp_path / f"cut{cut}.npz"
        q.write_bytes(data[:cut])
        with pytest.raises(SnapshotError) as e:
            read_snapshot(q)
        assert str(q) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "content",
    [b"hello, not a snapshot\n" * 10, b"", b"PK\x03\x04garbage" * 5, b"\x93NUMPY\x01\x00xx"],
)
def test_garbage_file(tmp_path, content):
    q = tmp_path / "g.npz"
    q.write_bytes(content)
    with pytest.raises(SnapshotError, match="g.npz"):
        read_snapshot(q)


def test_other_npz_and_npy(tmp_path):
    np.savez(tmp_path / "o.npz", a=np.arange(3))
    with pytest.raises(SnapshotError, match="missing"):
        read_snapshot(tmp_path / "o.npz")
    np.save(tmp_path / "o.npy", np.arange(3))
    with pytest.raises(SnapshotError, match="npy"):
        read_snapshot(tmp_path / "o.npy")
    with pytest.raises(SnapshotError, match="no such file"):
        read_snapshot(tmp_path / "nope.npz")


def test_tampered_rings_detected(tmp_path):
    p = write_snapshot(tmp_path / "s.npz", grid(2, 2))
    with np.load(p) as z:
        d = dict(z)
    d["cell_nodes"] = d["cell_nodes"][::-1].copy()  # rings no longer match the stored walls
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(SnapshotError, match="bad.npz"):
        read_snapshot(tmp_path / "bad.npz")


DATA = str(TEST_DATA)


def test_wall_breaks_round_trip(tmp_path):
    """Version 2 stores the wall breaks: a wall of a grid's margin cut at a node stays cut."""
    t = _decorate(grid(3, 2, sub=2), seed=5)
    n_walls = len(t.topology.wall_keys)
    junction = junction_nodes(t.topology, t.n_nodes)
    mid = [n for n in t.topology.outline.tolist() if not junction[n]]
    t.wall_break[mid[:3]] = True
    t.touch()
    assert len(t.topology.wall_keys) == n_walls + 3
    p = write_snapshot(tmp_path / "b.npz", t)
    back = read_snapshot(p)
    assert tissue_diff(t, back) == []
    assert back.topology.wall_keys == t.topology.wall_keys
    with np.load(p) as z:
        assert int(z["format_version"]) == 2 and z["node_wall_break"].sum() == 3


def test_version1_snapshot_still_reads():
    """tests/data/snapshot_v1.npz was written by jaxleaf before wall breaks (format 1, from
    auxin_growth.xml with a wall type and an element value set): it reads as a tissue without
    breaks, with its walls, transporters, types and run state."""
    p = os.path.join(DATA, "snapshot_v1.npz")
    with np.load(p) as z:
        assert int(z["format_version"]) == 1 and "node_wall_break" not in z
    t, extra = read_snapshot(p, with_extra=True)
    t.validate()
    assert not t.wall_break.any() and t.wall_break.shape == (t.n_nodes,)
    assert (t.n_nodes, t.n_cells, len(t.topology.wall_keys), t.step) == (22, 4, 9, 7)
    assert t.wall_state[(1, 2, 0)].tolist() == [[0, 0.254701], [0, 0.217027]]
    assert t.wall_type[(0, -1, 0)] == WALL_SOURCE
    assert t.elements[(t.cells[0][0], t.cells[0][1])] == (2.5, 1.25)
    assert extra["rng"].tolist() == [0, 1, 2, 3]


def test_version2_without_breaks_is_refused(tmp_path):
    t = _decorate(grid(2, 2), 0)
    p = write_snapshot(tmp_path / "c.npz", t)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if k != "node_wall_break"}
    np.savez(tmp_path / "d.npz", **arrays)
    with pytest.raises(SnapshotError, match="without node_wall_break"):
        read_snapshot(tmp_path / "d.npz")
