"""Fitting model parameters to data, differentiating through the forward model (the layer behind
``jaxleaf.fit``, ``jaxleaf.fit_batch`` and ``jaxleaf.fit_shape``).

Modules, in dependency order:

- ``errors``: :class:`FitError`;
- ``params``: fitted parameters, bounds and their transformed space (:class:`ParamSpec`);
- ``data``: reading, checking and writing data files, and the :class:`Targets` they give;
- ``forward``: the forward models of a chemistry fit (a fixed tissue, or the replay of a
  :class:`GrowthHistory` recorded by :func:`record_history`);
- ``problem``: :class:`Problem` (forward model, parameters, loss) and :func:`setup`;
- ``solve``: Levenberg-Marquardt, BFGS and the convergence test (:class:`Convergence`);
- ``optax_loop``: the optax optimiser factory and first-order loop;
- ``uncertainty``: Gauss-Newton standard errors; ``profile``: profile-likelihood intervals;
- ``report``: :class:`FitResult`, :func:`best_of`, the result files, plots and progress bar;
- ``optimise``: :func:`fit`, :func:`fit_batch` (multi-start, several data sets);
- ``shape``: mechanical parameters from cell shapes (:func:`fit_shape`);
- ``config``: fit files (:func:`load_fit`); ``synthetic``: synthetic data
  (``python -m jaxleaf.fitting --make-synthetic FIT.toml``); ``cli``: ``jaxleaf fit``.
"""

from .data import build_targets, loss_weights, read_data, write_data_csv
from .errors import FitError
from .forward import GrowthHistory, record_history, replay
from .optax_loop import make_optimizer
from .optimise import fit, fit_batch, resolve_solver
from .params import ParamSpec, param_specs
from .problem import Problem, setup
from .report import FitResult, best_of, write_outputs
from .shape import fit_shape, read_shape_data, synthetic_shape_columns
from .solve import Convergence
from .synthetic import synthetic_columns
from .uncertainty import Uncertainty, uncertainty

__all__ = ["fit", "fit_batch", "FitResult", "FitError", "Uncertainty", "GrowthHistory",
           "record_history", "replay", "read_data", "build_targets", "param_specs",
           "make_optimizer", "uncertainty", "write_outputs", "synthetic_columns",
           "write_data_csv", "ParamSpec", "Problem", "setup", "best_of", "resolve_solver",
           "Convergence", "loss_weights", "fit_shape", "read_shape_data",
           "synthetic_shape_columns"]
