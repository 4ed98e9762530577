"""Output-error (NOE, parallel-model) refinement of a network's local models: train for free run.

The HBT fits every leaf by one-step (equation-error) least squares: the regressors hold *measured* past outputs.
In a virtual sensor they hold the network's own past estimates instead, and a model that is excellent one step
ahead can drift or diverge when run that way (its errors feed back). Output-error training fits what the virtual
sensor does (Nelles, *Nonlinear System Identification*, Springer 2001, sec. 17.5 and 20.4, "simulation error" /
parallel model): with the tree's structure fixed, the parameters Theta of all leaves minimise

    J(Theta) = sum_k (y(k) - y_hat(k; Theta))^2,    y_hat from the free run of this output (:mod:`freerun`)

with the other outputs measured (the training error is the per-output virtual-sensor run on the training drive).

Gradient by a sensitivity recursion (real-time recurrent learning, the forward counterpart of backpropagation
through time): with ``S(k) = d y_hat(k) / d Theta`` (M (p + 1) entries),

    S(k) = [Phi_i(z(k)) x(k)]_i + sum_l (d y_hat(k) / d y_hat(k - l)) S(k - l)

where the first term is the direct dependence (eq. 1 with eq. 2: d y_hat / d theta_i = Phi_i x) and the sum runs
over the output's own lags; ``d y_hat(k) / d y_hat(k - l)`` includes the validities' dependence when the lag
schedules the network (eqs. 7-11, 13 differentiated, :func:`online_lmn.network.validity_gradient`). The Jacobian
of the residuals is ``S``: exact, no finite differences. ``scipy.optimize.least_squares`` (trust region
reflective) minimises J from the one-step solution, with a weak prior ``prior_weight`` pulling each parameter
towards it (directions the free run does not excite stay where the one-step fit put them).

Stability by construction: each leaf's autoregressive coefficients are optimised as reflection coefficients in
the box ``(-1, 1)`` (:func:`online_lmn.stability.reflection_to_ar`), which maps onto exactly the leaves whose poles
lie inside ``rho_max``, so no iterate is ever unstable. (Own lags with gaps, e.g. only y(k-1) and y(k-3), have no
such box: there the optimum is projected back (:func:`online_lmn.stability.project_stable`) with the AR part
frozen and the rest re-optimised.) The result is never worse on the training drive than the start. Nothing here
does I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .freerun import free_run
from .stability import ARPart, ar_to_reflection, is_stable, project_stable, reflection_to_ar

__all__ = ["refine_output_error", "sensitivities", "RefineResult"]

_K_MAX = 1.0 - 1e-9  # reflection coefficients stay strictly inside the unit interval


@dataclass
class RefineResult:
    theta: np.ndarray  # (M, p + 1), scaled coordinates
    cost_start: float  # mean squared free-run error before and after, on the training rows
    cost_end: float
    nfev: int
    projected_leaves: int  # leaves whose AR part had to be projected back (own lags with gaps only)
    status: str


def sensitivities(lin) -> np.ndarray:
    """``S(k) = d y_hat(k) / d Theta`` (N, M (p + 1)) of a :class:`~online_lmn.freerun.Linearisation`.

    The recursion ``S(k) - sum_l d_l(k) S(k - l) = D(k)`` (``D`` the direct term) is the lower triangular,
    banded system ``(I - F) S = D`` with ``F[k, k - l] = d_l(k)``, solved by forward substitution for every
    parameter at once (LAPACK's ``dtbtrs``, band width the largest own lag) instead of row by row in Python.
    """
    n, m = lin.phi.shape
    q = lin.x.shape[1]
    s = (lin.phi[:, :, None] * lin.x[:, None, :]).reshape(n, m * q)
    s[lin.saturated] = 0.0
    if not lin.lags or n == 0 or not np.any(lin.feedback):
        return s
    from scipy.linalg.lapack import dtbtrs

    width = max(lin.lags)
    band = np.zeros((width + 1, n))  # LAPACK's lower band storage: band[d, j] = A[j + d, j]
    band[0] = 1.0
    for i, lag in enumerate(lin.lags):
        if lag < n:
            band[lag, :n - lag] -= lin.feedback[lag:, i]
    out, info = dtbtrs(band, s, uplo="L", diag="U")
    if info != 0:  # pragma: no cover - a unit diagonal is never singular
        raise RuntimeError(f"the sensitivity recursion's solve failed (LAPACK info {info})")
    return out


class _Parameterisation:
    """Theta (M, q) <-> the optimiser's vector: reflection coefficients for each leaf's AR part when the own lags
    are contiguous, the raw parameters otherwise (and for every non-AR parameter)."""

    def __init__(self, theta0, part: ARPart, scale, rho_max, free: np.ndarray):
        self.shape, self.part, self.scale, self.rho = theta0.shape, part, scale, rho_max
        self.reflect = part.order > 0 and part.contiguous
        self.ar_idx = np.array([1 + j for j in part.columns if j >= 0], dtype=np.intp)
        self.base = theta0.copy()
        self.free = free  # (M, q) bool: entries the optimiser moves

    def to_vector(self, theta) -> np.ndarray:
        v = np.array(theta, dtype=float)
        if self.reflect:
            a = self.part.coefficients(theta, self.scale)
            for i in range(self.shape[0]):
                v[i, self.ar_idx] = ar_to_reflection(a[i], self.rho)
        return v[self.free]

    def bounds(self):
        lo = np.full(self.shape, -np.inf)
        hi = np.full(self.shape, np.inf)
        if self.reflect:
            lo[:, self.ar_idx], hi[:, self.ar_idx] = -_K_MAX, _K_MAX
        return lo[self.free], hi[self.free]

    def theta(self, v) -> tuple[np.ndarray, np.ndarray | None]:
        """Theta and, with reflection, d theta[i, ar] / d k[i] (M, L, L)."""
        full = self.base.copy()
        full[self.free] = v
        if not self.reflect:
            return full, None
        jac = np.empty((self.shape[0], self.ar_idx.size, self.ar_idx.size))
        theta = full.copy()
        for i in range(self.shape[0]):
            a, da = reflection_to_ar(full[i, self.ar_idx], self.rho)
            theta[i, self.ar_idx] = a * self.scale[self.ar_idx - 1]
            jac[i] = da * self.scale[self.ar_idx - 1][:, None]
        return theta, jac

    def chain(self, s: np.ndarray, jac) -> np.ndarray:
        """d y_hat / d v from d y_hat / d theta (N, M q)."""
        if jac is not None:
            s = s.reshape(s.shape[0], *self.shape).copy()
            ar = s[:, :, self.ar_idx]  # (N, M, L): d y_hat / d theta_ar
            s[:, :, self.ar_idx] = np.einsum("nml,mlk->nmk", ar, jac)
            s = s.reshape(s.shape[0], -1)
        return s[:, self.free.ravel()]


def _segments(lengths, start: int, max_rows: int, segment_rows: int) -> list[tuple[int, int, int]]:
    """Free runs ``(drive, a, b)``, rows [a, b) of drive ``drive``, for drives of ``lengths`` rows (an int: one
    drive). While the drives' estimated rows (each drive's beyond its first ``start``) total at most ``max_rows``,
    every drive whole. Beyond, free runs of ``segment_rows`` estimated rows (a drive shorter than that: whole),
    evenly spaced over the drives laid end to end, each inside one drive with its own ``start`` rows of measured
    initial conditions before it: as many as fit in ``max_rows`` (``max_rows // segment_rows`` of full length),
    however many drives."""
    lengths = [int(lengths)] if np.ndim(lengths) == 0 else [int(n) for n in lengths]
    est = np.array([max(n - start, 0) for n in lengths])
    total = int(est.sum())
    if total <= max_rows:
        return [(i, 0, n) for i, n in enumerate(lengths)]
    ends = np.cumsum(est)
    last = int(np.flatnonzero(est)[-1])
    for k in range(max(1, int(max_rows // np.mean(np.minimum(est[est > 0], segment_rows)))), 0, -1):
        runs = []
        for q in np.linspace(0, total - min(segment_rows, int(est[last])), k):
            d = int(np.searchsorted(ends, q, side="right"))
            rows = min(segment_rows, int(est[d]))
            a = min(int(q - (ends[d] - est[d])), int(est[d]) - rows)
            if (d, a, a + rows + start) not in runs:
                runs.append((d, a, a + rows + start))
        if sum(b - a - start for _, a, b in runs) <= max_rows:
            break
    return runs


def refine_output_error(net, spec, signals, start: int, bounds: dict | None, rho_max: float, *,
                        prior_weight: float = 1e-3, max_nfev: int = 60, max_rows: int = 6_000,
                        segment_rows: int = 1_500) -> RefineResult:
    """Minimise the free-run error of ``spec.output``'s network over ``signals`` (see the module docstring).

    Parameters
    ----------
    net : LocalModelNetwork
        The starting point (structure kept; its ``theta`` the one-step solution, every leaf stable).
    spec : RegressorSpec
    signals : mapping signal -> ndarray, or a list of them
        A drive, or several: each drive is run on its own (no lag reaches across a boundary).
    start : int
        First free-run row of each drive (the rows before are measured initial conditions).
    bounds : mapping output -> (low, high), optional
        Saturation of the fed-back estimates (as in prediction).
    rho_max : float
        Largest allowed spectral radius of every leaf's AR part.
    prior_weight : float
        Weight of the prior ``(theta - theta_start) / std(y)`` against the residuals ``(y - y_hat) / std(y)``.
    max_rows, segment_rows : int
        Longer drives are trained on evenly spaced free runs of ``segment_rows`` rows, ``max_rows`` in all, spread
        over the drives laid end to end (each segment starts from measured initial conditions; :func:`_segments`):
        the cost and memory of a Jacobian stay bounded (a 250k-row drive, or a hundred drives of 2,500 rows, would
        otherwise need a 250k x M (p + 1) matrix and its SVD at every iteration), and 150 s free runs are what a
        virtual sensor must hold after a dropout anyway.
    """
    from scipy.optimize import least_squares

    out = spec.output
    drives = list(signals) if isinstance(signals, (list, tuple)) else [signals]
    parts = [{c: np.asarray(v)[a:b] for c, v in drives[i].items()}
             for i, a, b in _segments([len(d[out]) for d in drives], start, max_rows, segment_rows)]
    y = np.concatenate([np.asarray(p[out], dtype=float)[start:] for p in parts])
    sy = float(np.std(y)) or 1.0
    part = ARPart.from_spec(spec)
    theta0 = net.theta.copy()
    if part.order:  # the start must be stable (the HBT's leaves are; a hand-made network need not be)
        a, changed = project_stable(part.coefficients(theta0, net.scale), rho_max)
        theta0 = part.with_coefficients(theta0, net.scale, a)
    w = np.sqrt(prior_weight) / sy
    cache: dict = {}

    def run(theta):
        """Estimates and d estimates / d theta over every segment's free run."""
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            model = net.with_theta(theta)
            est, sens = [], []
            for part in parts:
                fr = free_run({out: model}, {out: spec}, part, (out,), start, bounds, linearise=out)
                est.append(fr.estimate[out][start:])
                sens.append(fr.linearisation)
            cache[key] = (np.concatenate(est), sens)
        return cache[key]

    def cost(theta) -> float:
        return float(np.mean((run(theta)[0] - y) ** 2))

    def solve(par: _Parameterisation, theta_start):
        def fun(v):
            theta, _ = par.theta(v)
            return np.concatenate(((run(theta)[0] - y) / sy, w * (theta - theta0)[par.free]))

        def jac(v):
            theta, dj = par.theta(v)
            s = par.chain(np.vstack([sensitivities(lin) for lin in run(theta)[1]]), dj) / sy
            prior = np.eye(int(par.free.sum())) * w
            if dj is not None:  # the prior acts on theta; its AR entries move with the reflection coefficients
                prior = par.chain(np.diag(np.full(theta.size, w)), dj)[par.free.ravel()]
            return np.vstack((s, prior))

        lo, hi = par.bounds()
        v0 = np.clip(par.to_vector(theta_start), lo, hi)
        sol = least_squares(fun, v0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=max_nfev,
                            ftol=1e-6, xtol=1e-8)
        return par.theta(sol.x)[0], int(sol.nfev), str(sol.message)

    c_start = cost(theta0)
    par = _Parameterisation(theta0, part, net.scale, rho_max, np.ones(theta0.shape, dtype=bool))
    theta, nfev, status = solve(par, theta0)
    projected = 0
    if part.order and not par.reflect and not is_stable(part.coefficients(theta, net.scale), rho_max).all():
        a, changed = project_stable(part.coefficients(theta, net.scale), rho_max)
        projected = int(changed.sum())
        theta = part.with_coefficients(theta, net.scale, a)
        free = np.ones(theta.shape, dtype=bool)
        free[np.ix_(np.flatnonzero(changed), [1 + j for j in part.columns if j >= 0])] = False
        theta, more, status = solve(_Parameterisation(theta, part, net.scale, rho_max, free), theta)
        nfev += more
    if cost(theta) > c_start:  # never worse on the training drive than where it started
        theta, status = theta0, f"kept the start ({status})"
    return RefineResult(theta, c_start, cost(theta), nfev, projected, status)
