"""Array types with shapes (jaxtyping) for the public functions' signatures.

The annotations document shapes and dtypes; they cost nothing at run time. The tests run the
annotated functions under jaxtyping's checker with beartype (tests/test_typing.py), so a wrong
shape raises there and the annotations cannot drift from the code.

Dimension names (padded capacities: a padded row is masked, not absent):

- ``N``: nodes; ``C``: cells; ``E``: directed wall elements (half-edges); ``W``: walls;
- ``n_chem``: cell chemicals; ``nw``: wall-side chemicals (per membrane side, 2 per wall);
- ``B``: members of a batch.

``AnyFloat`` / ``AnyInt`` accept a JAX or a NumPy array (host tissues hold NumPy arrays);
results of device functions are JAX arrays (``Float[Array, ...]``).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Key, Real, Shaped

#: a JAX or NumPy array (the element type and shape are given with ``Float[AnyArray, ...]``)
AnyArray = Array | np.ndarray

#: ``(N, 2)`` node positions [length units]
Positions = Float[AnyArray, "N 2"]
#: a scalar: a Python number, a NumPy or a 0-d JAX array
Scalar = Real[ArrayLike, ""]
#: a JAX PRNG key (typed ``jax.random.key`` or a raw ``PRNGKey`` ``uint32[2]``)
PRNGKey = Key[Array, ""] | Shaped[Array, "2"]

__all__ = ["Array", "ArrayLike", "AnyArray", "Bool", "Float", "Int", "Key", "PRNGKey",
           "Positions", "Real", "Scalar", "Shaped"]
