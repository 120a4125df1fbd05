"""Chemistry/growth models, one file each, registered by name.

``MODELS = {name: class}``; :func:`get_model` looks one up (a clear error for an unknown name) and
:func:`model_from_params` builds one from VirtualLeaf-named parameters. The interface is in
:mod:`jaxleaf.models._base`.
"""

from .._growth import Housekeeping as Housekeeping
from ._base import AbstractModel as AbstractModel
from ._base import CellView as CellView
from ._base import WallRates as WallRates
from ._base import WallView as WallView
from ._base import param as param
from .auxin_growth import AuxinGrowth as AuxinGrowth
from .cell_types import CellTypes as CellTypes
from .diffusion import Diffusion as Diffusion
from .lateral_root import LateralRoot as LateralRoot
from .leaf_venation import LeafVenation as LeafVenation
from .meinhardt import Meinhardt as Meinhardt
from .morphogen import Morphogen as Morphogen
from .turing import Turing as Turing
from .venation import Venation as Venation

MODELS = {
    m.name: m for m in (Diffusion, Morphogen, Venation, LeafVenation, AuxinGrowth, Meinhardt,
                        Turing, LateralRoot, CellTypes)
}


def get_model(name: str) -> type[AbstractModel]:
    """The model class registered as ``name``."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(MODELS)}") from None


def model_from_params(name: str, params: dict | None = None) -> AbstractModel:
    """``get_model(name).from_params(params)``."""
    return get_model(name).from_params(dict(params or {}))
