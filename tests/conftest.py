"""Shared test configuration: float64, a seeded key fixture, tolerance helpers."""

import os
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxleaf

jaxleaf.enable_x64()  # before any array: importing jaxleaf leaves JAX's precision alone

# No persistent compilation cache in the test process: in-process `jaxleaf ... main()` calls would
# otherwise switch on the user's (~/.cache/jaxleaf/jax) for every later test, which then wrote
# into it (and a full run aborted inside JAX's cache write once). Subprocesses get the session's
# own cache explicitly (tests/_proc_cache.py).
os.environ["JAXLEAF_CACHE_DIR"] = ""

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path | None:
    """../shared beside the checkout (CI has it there), or None."""
    for p in (REPO.parent / "shared", REPO / "shared"):
        if p.is_dir():
            return p
    return None


@pytest.fixture
def key():
    return jax.random.PRNGKey(1234)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def tree_allclose(a, b, rtol=1e-10, atol=1e-12):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb)
    )


os.environ.setdefault("MPLBACKEND", "Agg")


# Every XLA:CPU executable holds ~3 memory mappings (its JIT code pages) for as long as JAX's
# caches keep it; the kernel allows `vm.max_map_count` (65530 here) per process. One pytest
# process that compiles tens of thousands of programs (the slow tier: fuzz tests over many
# capacities) then dies with a segmentation fault inside XLA's compile, wherever the limit is
# reached (it did twice, in tests/mechanics/test_hard_cases.py, after ~53 slow tests). Past a
# safe share of the limit the caches are cleared between tests, which returns the mappings
# (tests/test_conftest_maps.py checks both facts).
def _map_count() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: no such limit to watch
        return 0


def _map_limit() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 0


MAP_LIMIT = _map_limit()


def pytest_runtest_teardown(item, nextitem):
    n = _map_count()
    if os.environ.get("JAXLEAF_TEST_MAPLOG"):  # a record of the counts, to see the growth
        with open(os.environ["JAXLEAF_TEST_MAPLOG"], "a") as f:
            f.write(f"{n} {item.nodeid}\n")
    if MAP_LIMIT and n > MAP_LIMIT // 2:
        jax.clear_caches()
