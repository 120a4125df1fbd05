"""The fitting layer's one error: :class:`FitError`, raised for a fit that cannot be set up.

Defined in :mod:`jaxleaf.errors` (every jaxleaf error lives there); re-exported here so the fitting
modules and ``from jaxleaf.fitting.errors import FitError`` keep working.
"""

from __future__ import annotations

from ..errors import FitError as FitError

__all__ = ["FitError"]
