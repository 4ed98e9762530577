"""Weighted least squares of one local model (eqs. 4-6): the kernel shared by HBT training and RLS seeding.

``theta_i = (R' D_i R)^-1 R' D_i y`` with ``R = [1, z]`` (eq. 5) and ``D_i = diag(Phi_i)`` (eq. 6).

Numerical choice: the regressors are scaled to the unit cube, so the weighted information matrix
``A = R' D R`` is moderately conditioned; we add a tiny ridge ``ridge * (trace(A) / (p + 1))`` on the slope
entries (not the intercept) so that a leaf whose data hardly varies along some axis still has a unique, bounded
solution, and solve ``A theta = R' D y`` by a Cholesky factorisation (``numpy.linalg.cholesky`` and two triangular
solves through ``numpy.linalg.solve``). No explicit inverse is formed. Cholesky on the normal equations is what makes
an HBT fit of 250k rows take seconds; with the ridge it cannot fail on a positive semi-definite ``A``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["weighted_least_squares", "information_matrix", "global_least_squares"]

DEFAULT_RIDGE = 1e-8
_CHUNK = 8192


def _ridged(a: np.ndarray, slopes: np.ndarray, ridge: float) -> float:
    """Add the relative ridge (``ridge`` times the mean diagonal) to the slopes' diagonal of ``a``, in place."""
    reg = ridge * max(np.trace(a) / a.shape[0], 1e-300)
    a[slopes, slopes] += reg
    return reg


def _solved(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b`` by Cholesky; minimum-norm lstsq where ``a`` is singular (rows of zero weight only)."""
    try:
        c = np.linalg.cholesky(a)
        return np.linalg.solve(c.T, np.linalg.solve(c, b))
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def _regularised(r: np.ndarray, w: np.ndarray, ridge: float) -> tuple[np.ndarray, float]:
    a = (r * w[:, None]).T @ r
    return a, _ridged(a, np.arange(1, a.shape[0]), ridge)


def information_matrix(r: np.ndarray, w: np.ndarray, ridge: float = DEFAULT_RIDGE) -> np.ndarray:
    """Regularised weighted information matrix ``R' D R + ridge`` (shape (q, q)); R has the intercept first."""
    return _regularised(r, w, ridge)[0]


def weighted_least_squares(r: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: float = DEFAULT_RIDGE,
                           prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Solve eq. 4 for one leaf.

    Parameters
    ----------
    r : ndarray, shape (n, q)
        Regression matrix ``[1, z]`` (eq. 5).
    y : ndarray, shape (n,)
    w : ndarray, shape (n,)
        Validities of the leaf, the diagonal of D_i (eq. 6).
    ridge : float
        Relative ridge on the slopes (see the module docstring).
    prior : ndarray, shape (q,), optional
        What the ridge pulls the slopes towards (default zero): the parent's parameters when the HBT shrinks a
        new leaf towards the leaf it divides, so directions the leaf's data hardly excite keep the parent's values
        (a Gaussian prior centred on the parent).

    Returns
    -------
    theta : ndarray, shape (q,)
    info : ndarray, shape (q, q)
        The regularised information matrix ``R' D R``, kept for confidence (RLS seeding, effective parameters).
    """
    a, reg = _regularised(r, w, ridge)
    b = r.T @ (w * y)
    if prior is not None:
        b[1:] += reg * prior[1:]
    return _solved(a, b), a  # (singular only for an all-zero weight vector)


def global_least_squares(r: np.ndarray, phi: np.ndarray, y: np.ndarray, theta: np.ndarray, free: np.ndarray,
                         ridge: float = DEFAULT_RIDGE) -> np.ndarray:
    """Every leaf's parameters in the columns ``free`` estimated jointly, on the blended output: global estimation
    (Nelles, *Nonlinear System Identification*, Springer 2001, sec. 13.2), against eq. 4's local estimation of each
    leaf on its own.

    ``min || y - sum_i Phi_i (R theta_i) ||^2`` over ``theta_i[free]``, the other columns held at ``theta``'s
    values. Local estimation fits each leaf to the rows it is valid on, and where validities overlap the blend of
    the leaves (eq. 1) is not the least-squares fit of the network; globally the blend is. The same relative ridge
    on the slopes as :func:`weighted_least_squares`, here on the joint information matrix, and the same Cholesky
    solve.

    Parameters
    ----------
    r : ndarray, shape (n, q)
        Regression matrix ``[1, z]`` (eq. 5).
    phi : ndarray, shape (n, M)
        The leaves' validities (eq. 1's weights).
    y : ndarray, shape (n,)
    theta : ndarray, shape (M, q)
        The parameters to start from: the held columns keep their values.
    free : ndarray of bool, shape (q,)
        The columns estimated (the intercept is column 0).

    Returns
    -------
    theta : ndarray, shape (M, q)
    """
    theta = np.array(theta, dtype=float)
    free = np.asarray(free, dtype=bool)
    n_leaves, q = phi.shape[1], int(free.sum())
    a, b = np.zeros((n_leaves * q, n_leaves * q)), np.zeros(n_leaves * q)
    for lo in range(0, len(y), _CHUNK):  # the normal equations by blocks of rows: memory O(chunk M q)
        rows = slice(lo, lo + _CHUNK)
        p = phi[rows]
        held = np.einsum("nm,nm->n", p, r[rows][:, ~free] @ theta[:, ~free].T)
        x = (p[:, :, None] * r[rows][:, None, free]).reshape(len(p), -1)  # leaf-major: leaf i's columns together
        a += x.T @ x
        b += x.T @ (y[rows] - held)
    _ridged(a, np.flatnonzero(np.tile(np.flatnonzero(free) > 0, n_leaves)), ridge)
    theta[:, free] = _solved(a, b).reshape(n_leaves, q)  # (singular only for a leaf no row is valid on)
    return theta
