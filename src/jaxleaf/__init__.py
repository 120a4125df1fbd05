"""jaxleaf: a JAX-vectorised, differentiable re-implementation of VirtualLeaf (Merks et al. 2011).

Importing jaxleaf enables 64-bit floats in JAX (``jax_enable_x64``): the chemistry, fitting and the
energy tests need them. Scenes can still run in float32 (``[run] dtype = "float32"``).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._construct import grid as grid, hex_tissue as hex_tissue, one_cell as one_cell
from ._construct import random_tissue as random_tissue, rectangle as rectangle
from ._energy import Hamiltonian as Hamiltonian, MechParams as MechParams
from ._metropolis import relax as relax
from ._state import Capacity as Capacity, TissueState as TissueState, pack as pack
from ._state import unpack_into as unpack_into
from ._tissue import Tissue as Tissue, TissueError as TissueError

__version__ = "0.1.0"
