"""jaxleaf: a JAX-vectorised, differentiable re-implementation of VirtualLeaf (Merks et al. 2011).

Importing jaxleaf enables 64-bit floats in JAX (``jax_enable_x64``): the chemistry, fitting and the
energy tests need them. Scenes can still run in float32 (``[run] dtype = "float32"``).

Public surface (everything else is private and may change):
- tissues: :class:`Tissue` (host, numpy), :class:`TissueState` (padded device pytree), ``pack``,
  ``unpack_into``, constructors ``one_cell``, ``rectangle``, ``grid``, ``hex_tissue``,
  ``random_tissue``;
- mechanics: :class:`MechParams`, :class:`Hamiltonian`, ``relax``, :class:`Simulation`;
- chemistry: :class:`Chemistry`, ``integrate``, ``solve_chemistry``, ``models``;
- screening: ``screen``, ``load_screen``, :class:`BatchSimulation`, ``integrate_batch``,
  ``use_host_devices``;
- fitting: ``fit``, ``fit_batch``, ``record_history``, :class:`FitResult`; mechanical
  equilibrium with implicit gradients: ``equilibrium``, :class:`EquilibriumSolver`;
- files: ``read_snapshot``/``write_snapshot``, ``read_leafml``/``write_leafml``, ``write_vtu``,
  ``write_pvd``, ``write_cell_csv``, ``write_wall_csv``.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._batch import BatchSimulation as BatchSimulation, integrate_batch as integrate_batch
from ._construct import grid as grid, hex_tissue as hex_tissue, one_cell as one_cell
from ._construct import random_tissue as random_tissue, rectangle as rectangle
from ._energy import Hamiltonian as Hamiltonian, MechParams as MechParams
from ._export import cell_table as cell_table, wall_table as wall_table
from ._export import write_cell_csv as write_cell_csv, write_pvd as write_pvd
from ._export import write_vtu as write_vtu, write_wall_csv as write_wall_csv
from ._export import write_wall_vtu as write_wall_vtu
from ._leafml import LeafMLError as LeafMLError, map_parameters as map_parameters
from ._leafml import read_leafml as read_leafml, write_leafml as write_leafml
from ._metropolis import relax as relax
from ._simulate import MechanicsOptions as MechanicsOptions, Simulation as Simulation
from ._simulate import SimulationError as SimulationError, TopologyOptions as TopologyOptions
from ._snapshot import SnapshotError as SnapshotError
from ._snapshot import read_snapshot as read_snapshot, write_snapshot as write_snapshot
from ._state import Capacity as Capacity, TissueState as TissueState, pack as pack
from ._state import unpack_into as unpack_into
from ._tissue import Tissue as Tissue, TissueError as TissueError
from ._runner import Result as Result, run as run
from ._scene import Scene as Scene, SceneError as SceneError, load_scene as load_scene
from ._stats import stats as stats

# Chemistry and fitting (and so diffrax) are imported on first use: a mechanics-only scene never
# loads it.
_LAZY = {"Chemistry": "._chemistry", "ChemistryError": "._chemistry", "integrate": "._chemistry",
         "solve_chemistry": "._chemistry", "models": ".models", "MODELS": ".models",
         "get_model": ".models", "fit": "._fit", "fit_batch": "._fit", "FitError": "._fit",
         "FitResult": "._fit", "GrowthHistory": "._fit", "record_history": "._fit",
         "screen": "._screen", "load_screen": "._screen", "ScreenError": "._screen",
         "ScreenSpec": "._screen", "ScreenResult": "._screen",
         "use_host_devices": "._screen", "equilibrium": "._equilibrium",
         "EquilibriumSolver": "._equilibrium"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod = importlib.import_module(_LAZY[name], __name__)
        return mod if name == "models" else getattr(mod, name)
    raise AttributeError(f"module 'jaxleaf' has no attribute {name!r}")

__version__ = "0.1.0"
