"""64-bit floats: switched on by one explicit call, checked where jaxleaf needs them.

jaxleaf used to switch ``jax_enable_x64`` on for the whole process at import; a library should not
change a global setting behind its user's back (diffrax and optax leave it alone too). Now
:func:`enable_x64` is the documented call, and every entry point that builds float64 device state
or runs a float64-only solver calls :func:`require_x64` first: with the flag off, JAX would
silently build float32 arrays from float64 data (and the chemistry, fitting and equilibrium
tolerances, 1e-9 and below, could not be met), so an error says what to call instead.
"""

from __future__ import annotations

import jax
import numpy as np

from .errors import SimulationError

#: The one line every precision error ends with.
HOW = ("call jaxleaf.enable_x64() first, before any JAX array is created (or set "
       "JAX_ENABLE_X64=1)")


def enable_x64() -> None:
    """Switch on 64-bit floats in JAX (``jax.config.update("jax_enable_x64", True)``) for this
    process.

    jaxleaf's default precision is float64 (``[run] dtype = "float64"``); the chemistry, fitting
    and mechanical-equilibrium solvers need it. Call this once, right after ``import jaxleaf`` and
    before any JAX array is created: arrays made before it stay 32-bit (a model built earlier
    keeps float32 parameters). The ``jaxleaf`` command, ``python -m jaxleaf...`` entry points and
    the Dask workers of a screen call it themselves. A float32 scene (``[run] dtype =
    "float32"``) runs without it.
    """
    jax.config.update("jax_enable_x64", True)


def x64_enabled() -> bool:
    """Whether JAX makes 64-bit floats in this process (``jax_enable_x64``)."""
    return bool(jax.config.jax_enable_x64)


def require_x64(what: str, dtype=np.float64) -> None:
    """Raise :class:`jaxleaf.SimulationError` (one line naming ``what`` and :func:`enable_x64`)
    when ``dtype`` is float64 and 64-bit floats are off in JAX; nothing for other dtypes."""
    if np.dtype(dtype) != np.float64 or x64_enabled():
        return
    raise SimulationError(f"{what} needs 64-bit floats, which are off in JAX: {HOW}")
