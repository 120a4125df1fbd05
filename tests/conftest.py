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
