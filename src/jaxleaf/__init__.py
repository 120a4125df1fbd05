"""jaxleaf: a JAX-vectorised, differentiable re-implementation of VirtualLeaf (Merks et al. 2011).

64-bit floats: jaxleaf's default precision is float64, which JAX has off by default. Call
``jaxleaf.enable_x64()`` once, right after ``import jaxleaf`` and before any JAX array is created
(importing jaxleaf changes no JAX setting); without it, anything that needs float64 (a float64
scene or Simulation, ``pack``, the fits, ``equilibrium``) raises :class:`SimulationError` saying
so. A float32 scene (``[run] dtype = "float32"``) runs without it. The ``jaxleaf`` command calls
it itself::

    import jaxleaf as jl
    jl.enable_x64()
    result = jl.run(jl.load_scene("configs/demo.toml"))

Public surface (everything else is private and may change; ``jaxleaf.__all__`` lists it):
- precision: ``enable_x64``;
- errors (all defined in :mod:`jaxleaf.errors`): :class:`JaxleafError`, the base of
  :class:`TissueError`, :class:`SimulationError` (and its :class:`ChemistryError`),
  :class:`SceneError`, :class:`LeafMLError`, :class:`SnapshotError`, :class:`ConvertError`,
  :class:`FitError`, :class:`ScreenError`;
- tissues: :class:`Tissue` (host, numpy), :class:`TissueState` (padded device pytree, the pair of
  :class:`Graph`, the topology, and :class:`Data`, the dynamic arrays), ``pack``, ``unpack_into``,
  constructors ``one_cell``, ``rectangle``, ``grid``, ``hex_tissue``, ``random_tissue``;
- scenes: ``load_scene``, :class:`Scene`, ``run``, :class:`Result`, ``stats``;
- mechanics: :class:`MechParams`, :class:`Hamiltonian`, ``relax``, :class:`Simulation` (its
  steps' records: :class:`StepRecord`), :class:`ConstantGrowth`, :class:`Housekeeping`;
- chemistry: :class:`Chemistry`, ``integrate``, ``solve_chemistry`` (``solver``: a name or a
  ``diffrax.AbstractSolver``), ``models`` (``MODELS``, ``get_model``; model-writing helpers in
  :mod:`jaxleaf.models`);
- screening: ``screen``, ``load_screen``, :class:`BatchSimulation` (its members' records:
  :class:`BatchStepRecord`), ``integrate_batch``,
  ``use_host_devices``;
- fitting: ``fit``, ``fit_batch`` (``adjoint``: a name or a ``diffrax.AbstractAdjoint``),
  ``record_history``, :class:`FitResult`, ``read_data``, ``synthetic_columns``,
  ``write_data_csv``; cell shapes: ``fit_shape``, ``synthetic_shape_columns``,
  ``read_shape_data``; mechanical equilibrium with implicit gradients: ``equilibrium``,
  :class:`EquilibriumSolver`;
- files and pictures: ``read_snapshot``/``write_snapshot``, ``read_leafml``/``write_leafml``,
  ``convert``, ``write_vtu``, ``write_pvd``, ``write_cell_csv``, ``write_wall_csv``, ``render``,
  ``write_movie``.
"""

from types import ModuleType as _ModuleType

from .mechanics.batch import BatchSimulation as BatchSimulation
from .mechanics.batch import integrate_batch as integrate_batch
from .tissue.construct import grid as grid, hex_tissue as hex_tissue, one_cell as one_cell
from .tissue.construct import random_tissue as random_tissue, rectangle as rectangle
from .mechanics.energy import Hamiltonian as Hamiltonian, MechParams as MechParams
from .io.export import cell_table as cell_table, wall_table as wall_table
from .io.export import write_cell_csv as write_cell_csv, write_pvd as write_pvd
from .io.export import write_vtu as write_vtu, write_wall_csv as write_wall_csv
from .io.export import write_wall_vtu as write_wall_vtu
from .mechanics.growth import ConstantGrowth as ConstantGrowth, Housekeeping as Housekeeping
from .io.leafml import LeafMLError as LeafMLError, map_parameters as map_parameters
from .io.leafml import read_leafml as read_leafml, write_leafml as write_leafml
from .io.convert import ConvertError as ConvertError, convert as convert
from .mechanics.metropolis import relax as relax
from .mechanics.records import StepRecord as StepRecord
from .mechanics.records import BatchStepRecord as BatchStepRecord
from .precision import enable_x64 as enable_x64
from .errors import ChemistryError as ChemistryError, FitError as FitError
from .errors import JaxleafError as JaxleafError, ScreenError as ScreenError
from .io.render import render as render, write_movie as write_movie
from .mechanics.simulate import MechanicsOptions as MechanicsOptions
from .mechanics.simulate import Simulation as Simulation, SimulationError as SimulationError
from .mechanics.simulate import TopologyOptions as TopologyOptions
from .io.snapshot import SnapshotError as SnapshotError
from .io.snapshot import read_snapshot as read_snapshot, write_snapshot as write_snapshot
from .tissue.packing import Capacity as Capacity, Data as Data, Graph as Graph
from .tissue.packing import TissueState as TissueState, pack as pack
from .tissue.packing import unpack_into as unpack_into
from .tissue.tissue import Tissue as Tissue, TissueError as TissueError
from .scene.runner import Result as Result, run as run
from .scene.scene import Scene as Scene, SceneError as SceneError, load_scene as load_scene
from .io.stats import stats as stats

# Chemistry and fitting (and so diffrax) are imported on first use: a mechanics-only scene never
# loads it. (Their error classes are eager: jaxleaf.errors imports nothing.)
_LAZY = {"Chemistry": ".chemistry.solver",
         "integrate": ".chemistry.solver", "solve_chemistry": ".chemistry.solver",
         "models": ".models", "MODELS": ".models", "get_model": ".models", "fit": ".fitting",
         "fit_batch": ".fitting", "FitResult": ".fitting", "GrowthHistory": ".fitting",
         "record_history": ".fitting", "read_data": ".fitting", "synthetic_columns": ".fitting",
         "write_data_csv": ".fitting", "fit_shape": ".fitting",
         "synthetic_shape_columns": ".fitting", "read_shape_data": ".fitting",
         "screen": ".screening.run", "ScreenResult": ".screening.run",
         "load_screen": ".screening.spec",
         "ScreenSpec": ".screening.spec", "use_host_devices": ".screening.devices",
         "equilibrium": ".mechanics.equilibrium",
         "EquilibriumSolver": ".mechanics.equilibrium"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod = importlib.import_module(_LAZY[name], __name__)
        return mod if name == "models" else getattr(mod, name)
    raise AttributeError(f"module 'jaxleaf' has no attribute {name!r}")


__version__ = "0.1.0"

#: Every public name, eager and lazy (``from jaxleaf import *`` imports the lazy ones too, and so
#: loads diffrax); the layer subpackages (``tissue``, ``mechanics``, ...) are not public names.
__all__ = sorted(
    [n for n, v in globals().items() if not n.startswith("_") and n != "annotations"
     and not isinstance(v, _ModuleType)] + list(_LAZY))


def __dir__():
    # the lazy names are not module globals until first use: list them for dir() and IDEs
    return sorted(set(globals()) | set(_LAZY))
