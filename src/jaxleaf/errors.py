"""Every exception class of jaxleaf, in one module at the bottom of the layer order (issue #18).

This module imports nothing from jaxleaf, so any layer (``precision`` included) imports it at
module level without a cycle. The layers keep their names too: each class is re-exported from
the module that defined it before (``from jaxleaf.scene.schema import SceneError`` still works),
and the public ones from ``jaxleaf``.

Which layer raises which:

- :class:`TissueError` (``ValueError``): ``tissue`` (``tissue.tissue``, ``tissue.validate``) and
  the LeafML reader's tissue checks; a tissue breaks an invariant.
- :class:`SimulationError` (``RuntimeError``): ``precision.require_x64`` (float64 asked for but off
  in JAX) and ``mechanics.simulate`` (a run cannot continue).
- :class:`ChemistryError` (a :class:`SimulationError`): ``chemistry`` (``field``, ``solver``); a
  failed solve, naming the step, the cells and the chemical.
- :class:`LeafMLError`, :class:`SnapshotError`, :class:`ConvertError` (``ValueError``): ``io``
  (``leafml``, ``snapshot``, ``convert``); a file that cannot be read or converted.
- :class:`SceneError`, :class:`ResumeError` (``ValueError``): ``scene`` (``schema``, ``resolve``,
  ``build``, ``outputs``; ``checkpoint``, ``runner``); an invalid scene file, a run directory that
  cannot be resumed.
- :class:`FitError` (``ValueError``): ``fitting``; a fit that cannot be set up.
- :class:`ScreenError` (``ValueError``): ``screening`` (``spec``, ``store``); an invalid screen
  file.

Each error also derives from :class:`JaxleafError`, so ``except jaxleaf.JaxleafError`` catches
any of them; the builtin base each one had (``ValueError``, ``RuntimeError``) is kept, so
``except ValueError`` code behaves as before. :class:`RenderInterrupted` (``scene.drive``) lives
here as well but is no error: it is a ``KeyboardInterrupt`` (Ctrl-C during rendering, after the
simulation finished) and deliberately not a :class:`JaxleafError`, so ``except JaxleafError``
never swallows a Ctrl-C.
"""

from __future__ import annotations

from pathlib import Path


class JaxleafError(Exception):
    """Base of every jaxleaf error; each subclass also keeps its builtin base (``ValueError`` or
    ``RuntimeError``)."""


# ----------------------------------------------------------------------------- tissue
class TissueError(JaxleafError, ValueError):
    """A tissue violates an invariant; the message names the element."""


# ----------------------------------------------------------------------------- mechanics
class SimulationError(JaxleafError, RuntimeError):
    """A run cannot continue (failed chemistry solve, invalid tissue); the message says where."""


# ----------------------------------------------------------------------------- chemistry
class ChemistryError(SimulationError):
    """The chemistry solve failed; the message names the step, the cells and the chemical."""


# ----------------------------------------------------------------------------- io
class LeafMLError(JaxleafError, ValueError):
    """A LeafML file cannot be read; the message names the file and the offending element."""


class SnapshotError(JaxleafError, ValueError):
    """A file is not a readable jaxleaf snapshot; the message names the file and the problem."""


class ConvertError(JaxleafError, ValueError):
    """A conversion cannot be done; ``str(err)`` is ``FILE: message``."""


# ----------------------------------------------------------------------------- scene
class SceneError(JaxleafError, ValueError):
    """A scene is invalid. ``str(err)`` is one line: ``<file>: <key>: <message>``."""

    def __init__(self, file, key: str | None, message: str):
        self.file = str(file)
        self.key = key
        self.message = message
        super().__init__(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")


class ResumeError(JaxleafError, ValueError):
    """A run directory cannot be resumed; the message (one line) names the file and the problem."""


class RenderInterrupted(KeyboardInterrupt):
    """Ctrl-C while the pictures were rendered: the simulation itself was complete (or stopped
    with a checkpoint, ``stopped``) and every frame is saved; ``jaxleaf render DIR`` redraws.

    ``out`` is the run directory, ``step`` the tissue's step. A ``KeyboardInterrupt`` on purpose
    (the user pressed Ctrl-C), so not a :class:`JaxleafError`."""

    def __init__(self, out, step: int, stopped: bool = False):
        super().__init__(str(out))
        self.out, self.step, self.stopped = Path(out), int(step), stopped


# ----------------------------------------------------------------------------- fitting
class FitError(JaxleafError, ValueError):
    """A fit cannot be set up. ``str(err)`` is one line ``<file>: <key>: <message>`` (file and
    key left out when unknown)."""

    def __init__(self, message: str, key: str | None = None, file=None):
        self.file = None if file is None else str(file)
        self.key = key
        self.message = message
        parts = [p for p in (self.file, key) if p]
        super().__init__(": ".join(parts + [message]))

    def located(self, file, key: str | None = None) -> FitError:
        """The same error, naming ``file`` (and ``key`` when it had none)."""
        return FitError(self.message, self.key or key, file)


# ----------------------------------------------------------------------------- screening
class ScreenError(JaxleafError, ValueError):
    """A screen file is invalid. ``str(err)`` is one line: ``<file>: <key>: <message>``."""

    def __init__(self, file, key: str | None, message: str):
        self.file, self.key, self.message = str(file), key, message
        super().__init__(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")


__all__ = ["ChemistryError", "ConvertError", "FitError", "JaxleafError", "LeafMLError",
           "RenderInterrupted", "ResumeError", "SceneError", "ScreenError", "SimulationError",
           "SnapshotError", "TissueError"]
