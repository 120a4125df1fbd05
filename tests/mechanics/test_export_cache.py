"""Exported grow loops (``jaxleaf.mechanics.export_cache``): with the persistent cache on, a process
calls the serialised program of each capacity level instead of tracing ``grow_loop``; the trajectory
is the jitted loop's bit for bit, a second process reads the export and traces no grow loop, and a
corrupt file is replaced (never a wrong program).
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxleaf.mechanics import export_cache as _export_cache
from jaxleaf.mechanics import loop as _loop

#: Counts the traces of ``_loop.grow_loop`` (patched into the module, which the export path and
#: its fallback call); then a tiny growth (a few steps, one division), its final positions hashed.
COUNT = r"""
import functools
import jax
from jaxleaf.mechanics import loop as _loop
_orig = _loop.grow_loop.__wrapped__
traces = []
@functools.wraps(_orig)
def _counted(*a, **k):
    traces.append(1)
    return _orig(*a, **k)
counted = jax.jit(_counted, static_argnames=("ham", "criterion", "proposal", "check_simple",
                                             "yielding", "screen"))
"""
GROW = r"""
import hashlib
import jaxleaf as jl
t = jl.one_cell(n=8)
p = jl.MechParams(lambda_length=100.0, T=1.0, mc_stepsize=0.4, rel_perimeter_stiffness=2.0)
sim = jl.Simulation(t, params=p, seed=3)
while t.n_cells < 2:
    sim.advance(8)
sim.advance(2)
result = (t.n_cells, t.n_nodes, hashlib.sha256(t.pos.tobytes()).hexdigest())
"""
#: A new process with the persistent cache in argv[1]: prints the result, counters and traces.
CHILD = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
""" + COUNT + "_loop.grow_loop = counted\n" + GROW + r"""
from jaxleaf.mechanics import export_cache as _export_cache
print(json.dumps({"result": result, "stats": _export_cache.stats, "traced": len(traces)}))
"""


def _grow(monkeypatch) -> tuple:
    """(cells, nodes, position hash) of the tiny growth, and the grow loop's traces."""
    ns: dict = {}
    exec(COUNT, ns)
    monkeypatch.setattr(_loop, "grow_loop", ns["counted"])
    exec(GROW, ns)
    return ns["result"], len(ns["traces"])


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_exported_loop_same_trajectory_and_no_retrace(tmp_path, monkeypatch):
    plain, n = _grow(monkeypatch)  # the test process has no persistent cache: the engine's jit
    assert plain[0] >= 2 and n >= 1
    exports = tmp_path / "jaxleaf-exports"
    monkeypatch.setattr(_export_cache, "export_dir", lambda: exports)
    monkeypatch.setattr(_export_cache, "_programs", {})
    monkeypatch.setattr(_export_cache, "stats", {"exported": 0, "loaded": 0, "jit": 0})
    res, n = _grow(monkeypatch)  # traced (once per level), exported, written, called
    files = sorted(exports.glob(f"{_export_cache.source_hash()}/*.jaxexp"))
    assert res == plain and n == len(files) >= 1
    assert _export_cache.stats == {"exported": len(files), "loaded": 0, "jit": 0}
    # a new process reads the exports: same trajectory, no grow loop traced
    p = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path)], capture_output=True,
                       text=True, timeout=600, env=dict(os.environ, JAXLEAF_CACHE_DIR=""))
    assert p.returncode == 0, p.stderr[-3000:]
    second = json.loads(p.stdout.strip().splitlines()[-1])
    assert tuple(second["result"]) == plain and second["traced"] == 0
    assert second["stats"] == {"exported": 0, "loaded": len(files), "jit": 0}
    for f in files:  # truncated files: exported again, same trajectory
        f.write_bytes(f.read_bytes()[:100])
    monkeypatch.setattr(_export_cache, "_programs", {})
    res, n = _grow(monkeypatch)
    assert res == plain and n == len(files)
    assert _export_cache.stats["exported"] == 2 * len(files)
    assert _export_cache.stats["loaded"] == 0


def test_key_refuses_unhashed_code_and_tracks_avals():
    import jax

    from jaxleaf import Hamiltonian

    ham = Hamiltonian.from_names(("area", "wall_springs"))
    leaves = [np.zeros(3), np.int32(1)]
    td = jax.tree_util.tree_structure((0, 0))
    av = [jax.typeof(x) for x in leaves]
    k = _export_cache.program_key(ham, {"criterion": "virtualleaf"}, td, av)
    assert k is not None and k == _export_cache.program_key(ham, {"criterion": "virtualleaf"},
                                                            td, av)
    av2 = [jax.typeof(np.zeros(4)), av[1]]
    assert _export_cache.program_key(ham, {"criterion": "virtualleaf"}, td, av2) != k
    assert _export_cache.program_key(ham, {"criterion": "per_node"}, td, av) != k

    class UserRule:  # a node type from outside jaxleaf: its code is not in the key
        pass

    jax.tree_util.register_pytree_node(UserRule, lambda r: ((), None), lambda a, c: UserRule())
    td_user = jax.tree_util.tree_structure((UserRule(), 0))
    assert _export_cache.program_key(ham, {}, td_user, av[:1]) is None
    assert _export_cache.program_key(ham, {"f": lambda: 0}, td, av) is None


#: Fig. 2A-like members (seed and margin stiffness differ), one division or more each: the
#: batch tests' scene.
from test_batch import GROW as BATCH_SCENE  # noqa: E402


def _batch_run():
    """The members' final (cells, positions) after a BatchSimulation run."""
    import jaxleaf
    from jaxleaf.mechanics.batch import BatchSimulation

    scenes = [jaxleaf.load_scene(BATCH_SCENE, **m) for m in
              ({"run.seed": 1}, {"run.seed": 2, "mechanics.rel_perimeter_stiffness": 1.0})]
    b = BatchSimulation([s.simulation() for s in scenes], mode="map")
    b.run([s.steps for s in scenes])
    assert [st.label for st in b.status] == ["ok", "ok"]
    return [(s.tissue.n_cells, s.tissue.pos.copy()) for s in b.sims]


def _same(a, b):
    assert [x[0] for x in a] == [x[0] for x in b]
    for (_, p), (_, q) in zip(a, b):
        np.testing.assert_array_equal(p, q)


@pytest.mark.slow  # ~30-60 s of compiles on the 2-core machine: make test-slow
def test_batch_exported_loop_same_members_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.setattr(_export_cache, "export_dir", lambda: None)  # the engine's jit
    plain = _batch_run()
    assert max(n for n, _ in plain) >= 2, "no division happened"
    exports = tmp_path / "jaxleaf-exports"
    monkeypatch.setattr(_export_cache, "export_dir", lambda: exports)
    monkeypatch.setattr(_export_cache, "_pruned", [])
    for fresh in ("exported", "loaded"):  # written by this process, then read back from files
        monkeypatch.setattr(_export_cache, "_programs", {})
        monkeypatch.setattr(_export_cache, "batch_stats", {"exported": 0, "loaded": 0, "jit": 0})
        _same(_batch_run(), plain)
        files = sorted(exports.glob(f"{_export_cache.source_hash()}/*.jaxexp"))
        assert len(files) >= 1
        assert _export_cache.batch_stats == {"exported": 0, "loaded": 0, "jit": 0,
                                             fresh: len(files)}


def test_export_switch_and_pruning(tmp_path, monkeypatch):
    import jax

    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:  # (nothing compiles meanwhile: the process's XLA cache stays as it was)
        for v, on in (("", True), ("1", True), ("0", False), ("off", False)):
            monkeypatch.setenv("JAXLEAF_EXPORT", v)
            assert (_export_cache.export_dir() is not None) == on, v
        monkeypatch.setenv("JAXLEAF_EXPORT", "maybe")
        with pytest.raises(ValueError, match="JAXLEAF_EXPORT='maybe': allowed: 0"):
            _export_cache.export_dir()
        monkeypatch.setenv("JAXLEAF_EXPORT", "0")
        assert _export_cache.module_dir() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
    # pruning: other sources' folders and the old flat modules go, everything else stays
    root = tmp_path / "jaxleaf-exports"
    mine, other = _export_cache.source_hash(), "ab" * 32
    for p in (root / mine / "k.jaxexp", root / other / "k.jaxexp", root / "old.jaxexp",
              root / "old.jaxexp.123.tmp", root / "notes.txt", root / "user" / "k.jaxexp"):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    monkeypatch.setattr(_export_cache, "export_dir", lambda: root)
    monkeypatch.setattr(_export_cache, "_pruned", [])
    assert _export_cache.module_dir() == root / mine
    left = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert left == sorted([f"{mine}/k.jaxexp", "notes.txt", "user/k.jaxexp"])
    (root / other).mkdir()  # pruned once per process, not at every call
    assert _export_cache.module_dir() == root / mine and (root / other).is_dir()
