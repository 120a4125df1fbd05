"""Chemistry/growth models, one file each, registered by name.

``MODELS = {name: class}``; :func:`get_model` looks one up (a clear error for an unknown name) and
:func:`model_from_params` builds one from VirtualLeaf-named parameters.

Writing a model (README "Writing a model", ``notebooks/write_a_model.ipynb``): subclass
:class:`AbstractModel` (fields made with :func:`param`, switches with :func:`switch`; device
code sees :class:`CellView`, :class:`WallView` and returns :class:`WallRates` /
:class:`Housekeeping`), with the host helpers
:func:`set_chemicals`, :func:`margin_cells`, :func:`cell_centroids_host`,
:func:`set_tip_source_walls`, :func:`wall_neighbours` and the wall types ``WALL_NORMAL``,
``WALL_SOURCE``, ``WALL_SINK``; a PIN model can subclass :class:`PinModel`. Model classes
follow equinox's abstract/final pattern (:class:`AbstractModel`'s docstring): the registered
models are final, not to be subclassed; share rules as functions.
"""

from ..mechanics.growth import Housekeeping as Housekeeping
from ._base import WALL_NORMAL as WALL_NORMAL
from ._base import WALL_SINK as WALL_SINK
from ._base import WALL_SOURCE as WALL_SOURCE
from ._base import AbstractModel as AbstractModel
from ._base import CellView as CellView
from ._base import WallRates as WallRates
from ._base import WallView as WallView
from ._base import cell_centroids_host as cell_centroids_host
from ._base import margin_cells as margin_cells
from ._base import param as param
from ._base import set_chemicals as set_chemicals
from ._base import set_tip_source_walls as set_tip_source_walls
from ._base import switch as switch
from ._base import wall_neighbours as wall_neighbours
from ._pin import PinModel as PinModel
from .auxin_growth import AuxinGrowth as AuxinGrowth
from .cell_types import CellTypes as CellTypes
from .diffusion import Diffusion as Diffusion
from .infection import Infection as Infection
from .lateral_root import LateralRoot as LateralRoot
from .leaf_venation import LeafVenation as LeafVenation
from .meinhardt import Meinhardt as Meinhardt
from .morphogen import Morphogen as Morphogen
from .my_model import MyModel as MyModel
from .turing import Turing as Turing
from .tutorial3 import Tutorial3 as Tutorial3
from .tutorials import Tutorial0 as Tutorial0
from .tutorials import Tutorial1A as Tutorial1A
from .tutorials import Tutorial1C as Tutorial1C
from .tutorials import Tutorial1D as Tutorial1D
from .venation import Venation as Venation

MODELS = {
    m.name: m for m in (Diffusion, Morphogen, Venation, LeafVenation, AuxinGrowth, Meinhardt,
                        Turing, LateralRoot, CellTypes)
}
# VirtualLeaf2021's remaining tutorial plugins and MyModel ("Bubbles")
MODELS.update({m.name: m for m in (Tutorial0, Tutorial1A, Tutorial1C, Tutorial1D, Tutorial3,
                                   MyModel)})
# VirtualLeaf2021's Infection plugin (a host hook after housekeeping)
MODELS[Infection.name] = Infection


def get_model(name: str) -> type[AbstractModel]:
    """The model class registered as ``name``."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(MODELS)}") from None


def model_from_params(name: str, params: dict | None = None) -> AbstractModel:
    """``get_model(name).from_params(params)``."""
    return get_model(name).from_params(dict(params or {}))



__all__ = ["AbstractModel", "CellView", "WallView", "WallRates", "Housekeeping", "param", "switch",
           "PinModel", "set_chemicals", "margin_cells", "cell_centroids_host",
           "set_tip_source_walls", "wall_neighbours", "WALL_NORMAL", "WALL_SOURCE", "WALL_SINK",
           "MODELS", "get_model", "model_from_params", *sorted(c.__name__ for c in MODELS.values())]
