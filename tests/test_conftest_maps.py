"""The guard in conftest.py against the per-process memory-mapping limit: compiled XLA:CPU
programs hold mappings until JAX's caches drop them, and clearing the caches returns them."""

import gc
import sys

import jax
import jax.numpy as jnp
import pytest
from conftest import _map_count

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/maps")


def test_compiled_programs_hold_mappings_until_the_caches_are_cleared():
    jax.clear_caches()
    gc.collect()
    base = _map_count()
    for i in range(30):  # 30 distinct programs (each shape compiles anew)
        jax.jit(lambda x: jnp.sin(x).sum())(jnp.ones(i + 1)).block_until_ready()
    grown = _map_count()
    assert grown - base >= 30, (base, grown)  # at least one mapping per live executable
    jax.clear_caches()
    gc.collect()
    assert _map_count() - base < (grown - base) // 2, (base, grown, _map_count())
