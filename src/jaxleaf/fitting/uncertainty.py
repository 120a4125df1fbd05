"""Gauss-Newton standard errors and correlations of fitted parameters (:func:`uncertainty`).

The Gauss-Newton curvature ``J^T J`` of the residuals at the optimum, with ``J`` from
``jax.jacfwd`` (diffrax ``ForwardMode``) in the transformed space, inverted into a covariance
(with a ``sigma`` column: ``(J^T J)^-1``, and the chi-square ``SSR`` per degree of freedom
reported; without: scaled by the residual variance ``s^2 = SSR / (n_obs - n_params)``), mapped to
the parameters by the delta method; flagged unreliable unless the fit converged. Caveat: this is a
local, linearised estimate; it assumes Gaussian, independent noise of equal variance (or the given
``sigma``), a model that can fit the data, and an identifiable optimum (the profiles of
:mod:`jaxleaf.fitting.profile` do not assume the loss is quadratic). Strongly correlated
parameters show up as large standard errors and correlations near +-1 (reported): such parameters
are not separately determined by the data, only a combination of them is (fit fewer parameters, or
measure other times/cells).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .params import _theta
from .problem import Problem
from .solve import gn_eval


@dataclasses.dataclass
class Uncertainty:
    """Gauss-Newton estimate at the optimum (see the module docstring for the caveats).

    ``stderr``: parameter standard errors (delta method); ``stderr_u``: in the transformed space
    (for log-fitted rates a relative error: ``value * exp(+-stderr_u)``); ``covariance`` and
    ``correlation`` ``(P, P)`` of the parameters; ``residual_variance`` ``s^2`` (SSR / dof of the
    weighted residuals: chi-square per degree of freedom when the data give ``sigma``); ``dof``;
    ``jtj_eigenvalues`` and ``condition`` (of the correlation-scaled ``J^T J``); ``identifiable``
    per parameter (finite, relative error below 50 %, no correlation above 0.99 in magnitude);
    ``sigma_given``: the data's ``sigma`` is taken as the noise (covariance ``(J^T J)^-1``),
    otherwise the noise is assumed equal for every observation and estimated (``s^2 (J^T J)^-1``);
    ``reliable``: computed at a converged optimum."""

    stderr: np.ndarray
    stderr_u: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    residual_variance: float
    dof: int
    jtj_eigenvalues: np.ndarray
    condition: float
    identifiable: np.ndarray
    sigma_given: bool = False
    chi2: float = math.nan
    reliable: bool = True

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.sigma_given else math.nan

    def chi2_check(self) -> str:
        """"" when chi-square per dof is plausible for ``dof`` (within 3.3 standard deviations
        of 1, normal approximation), else what it suggests."""
        if not self.sigma_given:
            return ""
        z = (self.chi2 - self.dof) / math.sqrt(2 * self.dof)
        if z > 3.3:
            return ("larger than the noise explains: sigma is too small or the model does not fit "
                    "the data; the standard errors are too small")
        if z < -3.3:
            return "smaller than expected: sigma is too large; the standard errors are too large"
        return ""


def uncertainty(problem: Problem, u, targets, sigma_given: bool = False) -> Uncertainty:
    """Gauss-Newton standard errors and correlations at transformed parameters ``u`` (see the
    module docstring for the assumptions). ``targets``: the device ``(obs, mask, weight)``;
    ``sigma_given``: the weights are ``1 / sigma`` of the noise (else it is estimated)."""
    ssr, _, H, _, _ = gn_eval(jnp.asarray(u)[None], targets, problem, False)
    return _gauss_newton(problem, u, np.asarray(H[0]), float(ssr[0]),
                         int(np.sum(np.asarray(targets[1]))), sigma_given)


def _gauss_newton(problem, u, jtj, ssr, n_obs, sigma_given=False, reliable=True) -> Uncertainty:
    u = jnp.asarray(u)
    jtj = np.asarray(jtj, float)
    P = jtj.shape[1]
    dof = max(n_obs - P, 1)
    s2 = float(ssr) / dof
    d = np.sqrt(np.maximum(np.diag(jtj), 0))
    dn = np.where(d > 0, d, 1.0)
    scaled = jtj / np.outer(dn, dn)
    eig = np.linalg.eigvalsh(scaled)
    cond = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    # sigma given: the weights are the noise, covariance (J^T J)^-1 and a chi-square test;
    # otherwise equal noise of unknown size, estimated by s^2 = SSR / dof
    cov_u = (1.0 if sigma_given else s2) * np.linalg.pinv(jtj, rcond=1e-14, hermitian=True)
    dtheta = np.asarray(jax.jacfwd(lambda uu: _theta(problem.specs, uu))(u)).diagonal()
    cov = cov_u * np.outer(dtheta, dtheta)
    se_u = np.sqrt(np.maximum(np.diag(cov_u), 0))
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    if np.any(d == 0):
        se_u = np.where(d == 0, np.inf, se_u)
        se = np.where(d == 0, np.inf, se)
    den = np.outer(se_u, se_u)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(den > 0, cov_u / den, 0.0)
    np.fill_diagonal(corr, 1.0)
    theta = np.asarray(_theta(problem.specs, u))
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(theta != 0, se / np.abs(theta), np.inf)
    off = np.abs(corr - np.eye(P))
    ident = np.isfinite(se) & (rel < 0.5) & (off.max(axis=1, initial=0.0) < 0.99)
    return Uncertainty(stderr=se, stderr_u=se_u, covariance=cov, correlation=corr,
                       residual_variance=s2, dof=dof, jtj_eigenvalues=eig, condition=cond,
                       identifiable=ident, sigma_given=bool(sigma_given),
                       chi2=float(ssr) if sigma_given else math.nan, reliable=bool(reliable))
