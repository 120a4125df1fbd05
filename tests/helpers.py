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
