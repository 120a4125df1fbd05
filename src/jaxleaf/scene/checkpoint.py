"""Checkpoints: every snapshot of a run stores, beside the tissue, the run state a resumed run
needs (:func:`checkpoint_extra`: seed, device capacity, start step, dtype, the chemistry's
dilution reference areas; :data:`CHECKPOINT_VERSION`); :func:`list_frames` finds them in a run
directory; :class:`ResumeError` says why a directory cannot be resumed
(:func:`jaxleaf.scene.runner.resume`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ResumeError as ResumeError

if TYPE_CHECKING:
    from .scene import Scene


#: Version of the resume information stored in every snapshot's ``extra``.
CHECKPOINT_VERSION = 1


def checkpoint_extra(sim, scene: Scene, start_step: int) -> dict:
    """The run state a resumed run needs beyond the tissue (stored as snapshot ``extra``)."""
    extra = {
        "checkpoint_version": np.int64(CHECKPOINT_VERSION),
        "seed": np.asarray(scene.seed),
        "capacity": np.asarray(tuple(sim.capacity), np.int64),
        "start_step": np.int64(start_step),
        "dtype": np.asarray(scene.data["run"]["dtype"]),
    }
    chem = sim.chemistry
    if chem is not None:
        # The cell areas of the last solve (dilution by growth): the tissue carries them
        # (Tissue.ref_area, None without dilution), a snapshot does not.
        ref = sim.tissue.ref_area if chem.dilution else None
        extra["chem_has_ref_area"] = np.bool_(ref is not None)
        extra["chem_ref_area"] = np.asarray(ref if ref is not None else np.zeros(0), np.float64)
    return extra


def _frame_step(p: Path) -> int:
    try:
        return int(p.stem)
    except ValueError:
        return -1


def list_frames(out: Path) -> list:
    """``out/frames/*.npz`` sorted by step (hidden temporaries excluded)."""
    frames = [p for p in (Path(out) / "frames").glob("*.npz") if not p.name.startswith(".")]
    return sorted((p for p in frames if _frame_step(p) >= 0), key=_frame_step)


