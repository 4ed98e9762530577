"""Stability of the local models' autoregressive parts: test, and projection into a disc of radius rho_max.

A local model of output y with own lags ``y(k-1) .. y(k-n)`` among its regressors has the autoregressive part
``y(k) = a_1 y(k-1) + ... + a_n y(k-n) + (the rest)``, whose poles are the roots of
``z^n - a_1 z^(n-1) - ... - a_n``. In free run (simulation mode, a virtual sensor) the leaf's own estimates are fed
back through exactly these coefficients: a pole outside the unit circle makes the local model diverge however good
its one-step fit. We require every leaf's spectral radius (largest pole modulus) to be at most
``rho_max = 1 - margin``.

Coefficients are physical (they act on y itself): the network keeps ``theta`` in scaled coordinates, where the
coefficient of the regressor ``y(k-l)`` in column j is ``theta[1 + j] = a_l * scale[j]`` (the output is not scaled).

The projection scales every pole outside the disc radially onto its rim, a hair inside (a complex pair stays a
conjugate pair, so the coefficients stay real), and leaves stable leaves untouched: the identity on the stable set.
Orders 1 and 2 (every preset) have closed forms, batched over leaves; higher orders go through the companion
matrix's eigenvalues.

Nothing here does I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .wls import DEFAULT_RIDGE, weighted_least_squares

__all__ = ["ARPart", "spectral_radius", "is_stable", "unstable_rows", "project_stable", "project_posterior",
           "stable_wls", "STABILITY_MARGIN", "stability_margins", "reflection_to_ar", "ar_to_reflection"]

STABILITY_MARGIN = {"vx": 0.001, "ay": 0.02, "yaw_rate": 0.02}
"""Default margin per output. vx's is small on purpose: a car's speed integrates its traction force, and drag alone
gives a pole at ``1 - 2 C_A vx Ts / m``, about 0.999 at 10 Hz; any larger margin would bias the one-step fit.
ay and yaw_rate are fast (poles of 0.3-0.8 at 10 Hz): 0.98 keeps every leaf's memory under 5 s."""

_TOL = 1e-12
# projected poles go this share inside the rim, so that rounding (and the sqrt(eps) error of a repeated pole's
# eigenvalue) cannot put them back outside
_CUSHION = 1e-6


def stability_margins(margin, outputs) -> dict[str, float]:
    """A margin per output from a float (all outputs), a mapping (missing outputs take the default) or None."""
    if margin is None:
        return {o: STABILITY_MARGIN.get(o, 0.02) for o in outputs}
    if isinstance(margin, dict):
        return {o: float(margin.get(o, STABILITY_MARGIN.get(o, 0.02))) for o in outputs}
    return {o: float(margin) for o in outputs}


@dataclass(frozen=True)
class ARPart:
    """Where an output's own lags sit among a network's regressors.

    ``columns[l - 1]`` is the regressor index of ``y(k-l)`` (-1 where that lag is not a regressor), for
    l = 1 .. order.
    """

    columns: tuple[int, ...]

    @property
    def order(self) -> int:
        return len(self.columns)

    @property
    def contiguous(self) -> bool:
        """Every lag 1 .. order is a regressor (every preset): the reflection parameterisation applies."""
        return all(j >= 0 for j in self.columns)

    @classmethod
    def from_spec(cls, spec) -> "ARPart":
        lags = {t.lag: j for j, t in enumerate(spec.terms) if t.signal == spec.output}
        order = max(lags, default=0)
        return cls(tuple(lags.get(lag, -1) for lag in range(1, order + 1)))

    def coefficients(self, theta: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """Physical AR coefficients (M, order) of scaled-coordinate parameters ``theta`` (M, p + 1)."""
        theta = np.atleast_2d(theta)
        a = np.zeros((theta.shape[0], self.order))
        for i, j in enumerate(self.columns):
            if j >= 0:
                a[:, i] = theta[:, 1 + j] / scale[j]
        return a

    def with_coefficients(self, theta: np.ndarray, scale: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``theta`` (a copy) with its AR part replaced by the physical coefficients ``a`` (M, order)."""
        theta = np.array(theta, dtype=float)
        for i, j in enumerate(self.columns):
            if j >= 0:
                theta[:, 1 + j] = a[:, i] * scale[j]
        return theta


def spectral_radius(a: np.ndarray) -> np.ndarray:
    """Largest pole modulus of each row's ``z^n - a_1 z^(n-1) - ... - a_n`` (a: (M, n)), shape (M,)."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    m, n = a.shape
    if n == 0:
        return np.zeros(m)
    if n == 1:
        return np.abs(a[:, 0])
    if n == 2:
        disc = a[:, 0] ** 2 + 4.0 * a[:, 1]
        root = np.sqrt(np.abs(disc))
        real = np.maximum(np.abs(a[:, 0] + root), np.abs(a[:, 0] - root)) / 2.0
        return np.where(disc >= 0, real, np.sqrt(np.abs(a[:, 1])))
    comp = np.zeros((m, n, n))
    comp[:, 0, :] = a
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.abs(np.linalg.eigvals(comp)).max(axis=1)


def is_stable(a: np.ndarray, rho_max) -> np.ndarray:
    """True for each row whose spectral radius is at most ``rho_max`` (a float, or one per row), to rounding.

    Orders up to 2 use the stability triangle of ``w^2 + c_1 w + c_2`` with ``c_l = -a_l / rho^l``
    (``|c_2| <= 1`` and ``|c_1| <= 1 + c_2``), a few vector operations: cheap enough for every online update.
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    rho = np.asarray(rho_max, dtype=float)
    if a.shape[1] == 2:
        a2 = a[:, 1]
        return (np.abs(a2) <= rho * rho + _TOL) & (np.abs(a[:, 0]) <= rho - a2 / rho + _TOL)
    if a.shape[1] == 1:
        return np.abs(a[:, 0]) <= rho + _TOL
    if a.shape[1] == 0:
        return np.ones(a.shape[0], dtype=bool)
    return spectral_radius(a) <= rho + _TOL


def unstable_rows(a: np.ndarray, rho_max: list, rows: list) -> list:
    """Which of ``rows`` of ``a`` (M, n) :func:`is_stable` finds unstable, for a few rows at a time (the leaves an
    online update changed): the same tests, on Python floats for orders up to 2 (at a handful of rows a list is
    cheaper than a numpy call), through :func:`is_stable` otherwise."""
    n = a.shape[1]
    if n == 0 or not rows:
        return []
    if n > 2:
        idx = np.asarray(rows)
        return idx[~is_stable(a[idx], np.asarray(rho_max)[idx])].tolist()
    coef = a.tolist()
    if n == 1:
        return [i for i in rows if abs(coef[i][0]) > rho_max[i] + _TOL]
    return [i for i in rows if abs(coef[i][1]) > rho_max[i] * rho_max[i] + _TOL
            or abs(coef[i][0]) > rho_max[i] - coef[i][1] / rho_max[i] + _TOL]


def project_stable(a: np.ndarray, rho_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale every pole outside radius ``rho_max`` onto it.

    Returns the projected coefficients (a new array) and a boolean mask of the rows that changed.
    """
    a = np.array(np.atleast_2d(a), dtype=float)
    changed = ~is_stable(a, rho_max)
    if not changed.any():
        return a, changed
    rim = rho_max * (1.0 - _CUSHION)
    for i in np.flatnonzero(changed):
        poles = np.roots(np.concatenate(([1.0], -a[i])))
        mod = np.abs(poles)
        poles = np.where(mod > rim, poles * (rim / np.maximum(mod, 1e-300)), poles)
        a[i] = -np.real(np.poly(poles))[1:]
    return a, changed


def project_posterior(theta: np.ndarray, p: np.ndarray, cols: np.ndarray, rest: np.ndarray, present: np.ndarray,
                      ar_scale: np.ndarray, a: np.ndarray, rho_max: float) -> np.ndarray:
    """One leaf's parameters ``theta`` (q,) with every pole of its AR part ``a`` (physical coefficients) scaled by
    one factor onto the disc of radius ``rho_max`` (``a_l -> a_l c^l``, which keeps absent lags absent), and the
    other parameters moved to their conditional mean given the new AR part under the RLS posterior N(theta, P):
    correlated parameters compensate (as :func:`stable_wls` re-estimates them offline) instead of keeping values
    that only fitted the unstable AR part. P is not changed: the data may still move the AR part inside the disc.

    ``cols`` are the AR part's columns in ``theta``, ``rest`` the leaf's other used columns, ``present`` which lags
    are present and ``ar_scale`` the scales of the AR columns (:class:`~online_lmn.stack.NetworkStack`)."""
    c = rho_max * (1.0 - _CUSHION) / float(spectral_radius(a[None, :])[0])
    target = (a * c ** np.arange(1, a.size + 1))[present] * ar_scale[present]
    shift = target - theta[cols]
    p_aa = p[cols][:, cols]
    if len(cols) == 2:  # the presets: a 2 x 2 solve in closed form
        det = p_aa[0, 0] * p_aa[1, 1] - p_aa[0, 1] * p_aa[1, 0]
        w = np.array([p_aa[1, 1] * shift[0] - p_aa[0, 1] * shift[1],
                      p_aa[0, 0] * shift[1] - p_aa[1, 0] * shift[0]]) / det
    else:
        w = np.linalg.solve(p_aa, shift)
    out = theta.copy()
    out[rest] += p[rest][:, cols] @ w
    out[cols] = target
    return out


def stable_wls(r: np.ndarray, y: np.ndarray, w: np.ndarray, part: ARPart, scale: np.ndarray, rho_max: float,
               ridge: float = DEFAULT_RIDGE, prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """Weighted least squares of one leaf (eq. 4) under the stability constraint.

    The unconstrained solution is kept when its AR part is stable. Otherwise the AR coefficients are projected
    (:func:`project_stable`) and fixed, and the other parameters are re-estimated by WLS on what the fixed AR part
    leaves of y, so they absorb what they can of the change.

    Returns ``theta``, the information matrix of the unconstrained problem (kept for RLS seeding) and whether the
    constraint was active.
    """
    theta, info = weighted_least_squares(r, y, w, ridge, prior)
    if part.order == 0:
        return theta, info, False
    a = part.coefficients(theta, scale)
    a_new, changed = project_stable(a, rho_max)
    if not changed[0]:
        return theta, info, False
    fixed = [1 + j for j in part.columns if j >= 0]
    free = [c for c in range(r.shape[1]) if c not in fixed]
    theta = part.with_coefficients(theta[None, :], scale, a_new)[0]
    rest = y - r[:, fixed] @ theta[fixed]
    theta[free], _ = weighted_least_squares(r[:, free], rest, w, ridge, None if prior is None else prior[free])
    return theta, info, True


def reflection_to_ar(k: np.ndarray, rho_max: float) -> tuple[np.ndarray, np.ndarray]:
    """AR coefficients of reflection coefficients, and their Jacobian: the stable set as a box.

    With ``|k_m| < 1`` for m = 1 .. n, the Levinson step-up recursion
    ``c^(m)_j = c^(m-1)_j + k_m c^(m-1)_(m-j)``, ``c^(m)_m = k_m`` gives a polynomial
    ``1 + c_1 w^-1 + ... + c_n w^-n`` with every root inside the unit circle (Schur-Cohn), and every such polynomial
    has one; ``a_l = -rho^l c_l`` then has every pole inside radius ``rho``. So a box ``-1 < k < 1`` is exactly
    the stable set, which lets an optimiser with bounds (``least_squares``) stay inside it.

    Returns ``a`` (n,) and ``da/dk`` (n, n).
    """
    k = np.asarray(k, dtype=float)
    n = k.size
    c = np.zeros(n)
    dc = np.zeros((n, n))
    for m in range(n):
        prev, dprev = c[:m].copy(), dc[:m].copy()
        for j in range(m):
            c[j] = prev[j] + k[m] * prev[m - 1 - j]
            dc[j] = dprev[j] + k[m] * dprev[m - 1 - j]
            dc[j, m] = prev[m - 1 - j]
        c[m] = k[m]
        dc[m] = 0.0
        dc[m, m] = 1.0
    powers = -(rho_max ** np.arange(1, n + 1))
    return powers * c, powers[:, None] * dc


def ar_to_reflection(a: np.ndarray, rho_max: float) -> np.ndarray:
    """Inverse of :func:`reflection_to_ar` (the step-down recursion) for a stable ``a`` (spectral radius below
    ``rho_max``)."""
    a = np.asarray(a, dtype=float)
    n = a.size
    c = -a / rho_max ** np.arange(1, n + 1)
    k = np.zeros(n)
    for m in range(n - 1, -1, -1):
        k[m] = c[m]
        if m:
            c = (c[:m] - k[m] * c[:m][::-1]) / (1.0 - k[m] ** 2)
    return k
