"""Shared test helpers: the repository's paths and the subprocess helpers of ``_proc_cache``.

Tests are laid out like the package (``tests/mechanics/`` for ``jaxleaf.mechanics``, ...); the
project-level tests (public API, layout, notebooks, typing) sit in ``tests/`` itself. pytest puts
``tests/`` on ``sys.path`` (``pythonpath`` in pyproject.toml), so every test imports these as
``from helpers import REPO``.
"""

from __future__ import annotations

from pathlib import Path

from _proc_cache import CACHE_DIR, live_ctrl_c, process_env

#: the repository root, its folders, and the test data
REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src" / "jaxleaf"
CONFIGS = REPO / "configs"
NOTEBOOKS = REPO / "notebooks"
DATA = REPO / "tests" / "data"
#: the workplace's shared references (VirtualLeaf's files and outputs); may be absent
SHARED = REPO.parent / "shared"

__all__ = ["REPO", "SRC", "CONFIGS", "NOTEBOOKS", "DATA", "SHARED", "CACHE_DIR", "live_ctrl_c",
           "process_env"]


def assert_colour_dh_is_energy_difference(state, ham, params):
    """For every colour of ``state``: one checkerboard batch of moves (``colour_batch``, key
    ``PRNGKey(colour)``) accepts some move, and its summed local dH equals the full energy's
    change, ``ham.energy`` after minus before (rtol 1e-9, atol 1e-9 |E|): the exactness every
    energy term must have."""
    import jax
    import numpy as np

    from jaxleaf.mechanics.geometry import cell_sums, reference_points
    from jaxleaf.mechanics.metropolis import colour_batch

    ref = reference_points(state)
    sums = cell_sums(state, state.data.pos, ref, moments=ham.needs_moments)
    e0 = ham.energy(state, params)
    for g in range(int(state.graph.n_colours)):
        pos, _, dh, nacc, _ = colour_batch(state, ham, params, state.data.pos, ref, sums, g,
                                           jax.random.PRNGKey(g))
        assert int(nacc) > 0
        e1 = ham.energy(state, params, pos)
        np.testing.assert_allclose(float(dh), float(e1 - e0), rtol=1e-9,
                                   atol=1e-9 * abs(float(e0)))
