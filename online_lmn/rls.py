"""Validity-weighted recursive least squares of local linear models: the kernel of the online learner.

Local weighted RLS (Nelles, *Nonlinear System Identification*, Springer 2001, sec. 14.6; also Nelles 1997), for
leaf i with validity Phi_i, regressor x = [1, z] and forgetting factor lambda_i::

    gamma_i = P_i x / (x' P_i x + r lambda_i / Phi_i)
    theta_i <- theta_i + gamma_i e_i
    P_i     <- (I - gamma_i x') P_i / lambda_i

``r`` is the measurement-noise variance of the output. With r = 1 this is Nelles' formula with P the inverse of the
forgetting-weighted information matrix; we carry P in the units of the parameter covariance instead (the offline
fit's sigma^2 (R' D_i R)^-1, see :func:`seed_covariance`), which is the same recursion for P / r: theta's trajectory
is identical, and trace(P) reads as a variance.

Anti-windup:

- validity-weighted forgetting ``lambda_i = 1 - (1 - lambda) Phi_i`` (:func:`leaf_forgetting`): a leaf forgets only
  as fast as it learns, so a barely active leaf keeps its memory;
- leaves whose validity is below an activity threshold are not touched at all (the caller masks them);
- a trace bound (:func:`bound_trace`): when trace(P_i) exceeds its bound, P_i is scaled down to it, so directions
  that are not excited cannot grow without limit;
- P stays exactly symmetric: the update is written ``P - (P x)(P x)' / (x' P x + r lambda_i / Phi_i)``, whose
  outer product is symmetric entry by entry in floating point (``gamma (P x)'`` would be symmetric in exact
  arithmetic only, and rounding would accumulate an antisymmetric part). With Phi_i > 0, lambda_i in (0, 1] and the
  trace bound, P stays symmetric positive definite (a rank-one downdate by less than P's own Rayleigh quotient,
  then a scaling).

Every function works on a batch of leaves (leading axis) and returns new arrays; nothing here does I/O.
:func:`rls_step` is the whole step the online learner takes (update, trace bound, the finite check);
:func:`rls_update` is its core recursion (:func:`online_lmn.kernels.rls` computes the same, as compiled loops).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rls_step", "rls_update", "leaf_forgetting", "bound_trace", "seed_covariance", "MIN_NOISE_VAR"]


def leaf_forgetting(phi: np.ndarray, lam: float) -> np.ndarray:
    """Validity-weighted forgetting factor ``lambda_i = 1 - (1 - lambda) Phi_i``."""
    return 1.0 - (1.0 - lam) * phi


def rls_update(theta: np.ndarray, p: np.ndarray, x: np.ndarray, e: np.ndarray, phi: np.ndarray,
               lam_i: np.ndarray, r: np.ndarray | float = 1.0):
    """One local weighted RLS step for a batch of leaves.

    The gain is written ``gamma_i = Phi_i P_i x / (Phi_i x' P_i x + r lambda_i)`` (``P x / (x' P x + r lambda /
    Phi)`` multiplied through by Phi_i), which is 0 for a leaf with no weight: its theta gains ``0 * e`` and its P
    loses ``0 * (P x)(P x)'`` and is divided by its lambda_i = 1, so both come out bit for bit (cheaper than
    gathering the leaves that learn and scattering them back).

    Parameters
    ----------
    theta : ndarray, shape (m, q)
    p : ndarray, shape (m, q, q)
        Symmetric positive definite covariances.
    x : ndarray, shape (m, q)
        Each leaf's regressor (intercept first).
    e : ndarray, shape (m,)
        Error driving the update: local ``y - x' theta_i`` or global ``y - y_hat`` (any finite value where
        ``phi_i = 0``).
    phi : ndarray, shape (m,)
        Validities, >= 0 (0: the leaf does not learn).
    lam_i : ndarray, shape (m,)
        Forgetting factors in (0, 1].
    r : float or ndarray, shape (m,)
        Measurement-noise variance.

    Returns
    -------
    theta, p, gamma : new arrays (the inputs are not modified)
    """
    px = np.matmul(p, x[:, :, None])[:, :, 0]  # P x, (m, q)
    g = phi / (phi * (x * px).sum(axis=1) + r * lam_i)  # gamma_i = g_i P_i x
    gamma = px * g[:, None]
    theta = theta + gamma * e[:, None]
    # (I - gamma x') P = P - g (P x)(P x)' since P is symmetric: each entry of the outer product is the product of
    # the same two numbers, so the result is exactly symmetric in floating point; then the forgetting
    p_new = px[:, :, None] * px[:, None, :]
    p_new *= (-g)[:, None, None]
    p_new += p
    p_new *= (1.0 / lam_i)[:, None, None]
    return theta, p_new, gamma


def rls_step(theta: np.ndarray, p: np.ndarray, x: np.ndarray, e: np.ndarray, phi: np.ndarray, lam_i: np.ndarray,
             r: np.ndarray, trace_max: np.ndarray):
    """One whole step of local weighted RLS for a batch of leaves, of which those with ``phi_i = 0`` stay exactly
    as they are: :func:`rls_update`, the trace bound (:func:`bound_trace`, on the leaves that learn) and the finite
    check.

    Parameters
    ----------
    theta, p, x, e, phi, lam_i, r
        As :func:`rls_update` (``r`` per leaf).
    trace_max : ndarray, shape (m,)
        Trace bound of each P.

    Returns
    -------
    theta, p : new arrays
    finite : ndarray of bool, shape (m,), or None
        None when the whole result is finite (the common case); otherwise which leaves' results are: a caller
        must not keep the others, so that no NaN or inf can ever enter the model.
    """
    theta, p_new, _ = rls_update(theta, p, x, e, phi, lam_i, r)
    p_new = bound_trace(p_new, np.where(phi > 0.0, trace_max, np.inf))
    if math.isfinite(theta.sum() + p_new.sum()):
        return theta, p_new, None
    return theta, p_new, np.isfinite(theta).all(axis=1) & np.isfinite(p_new).all(axis=(1, 2))


def bound_trace(p: np.ndarray, trace_max: np.ndarray) -> np.ndarray:
    """Scale each P_i whose trace exceeds ``trace_max[i]`` down to it (returns a new array only if needed)."""
    tr = np.trace(p, axis1=1, axis2=2)
    over = tr > trace_max
    if not over.any():
        return p
    p = p.copy()
    p[over] *= (trace_max[over] / tr[over])[:, None, None]
    return p


MIN_NOISE_VAR = 1e-12
"""Floor of a leaf's measurement-noise variance ``r`` (squared SI units: a standard deviation of 1e-6, far below any
sensor's noise or resolution). A fit that predicts its training rows exactly (an output that never moved, as ay on a
straight line, or noiseless signals) has a residual variance of zero, which would make the gain's denominator
``w x'Px + r lambda`` zero (its seed covariance is ``r`` times a matrix, zero too) and the update a division by
zero. At the floor the leaf stays as confident as that fit was, and finite."""


def seed_covariance(info: np.ndarray, noise_var: float, ridge: float = 1e-4) -> np.ndarray:
    """Initial covariance of a leaf from the offline fit: ``sigma^2 (R' D_i R + rho I)^-1``.

    ``info`` is the leaf's weighted information matrix (q, q) over the training rows; the relative ridge
    ``rho = ridge * trace(info) / q`` keeps directions the training data never excited bounded instead of
    infinitely uncertain. Solved by Cholesky, not by an explicit inverse of an ill-conditioned matrix.
    """
    q = info.shape[0]
    a = info + ridge * max(np.trace(info) / q, 1e-12) * np.eye(q)
    c = np.linalg.cholesky(a)
    ci = np.linalg.solve(c, np.eye(q))  # C^-1 (triangular)
    p = noise_var * (ci.T @ ci)
    return 0.5 * (p + p.T)
