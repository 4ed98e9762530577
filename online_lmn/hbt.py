"""Hierarchical binary tree (HBT) training of a local model network, the seed paper's steps I-IV.

I.   One global linear model, Phi_1 = 1, fitted by weighted least squares (eq. 4).
II.  The worst leaf: the largest local loss ``sum_n Phi_i(u_n) e_n^2``, with e the error of the whole network.
III. Every division of that leaf: halve its hyper-rectangle on each allowed axis; for each candidate build psi and
     1 - psi (III a), the children's validities Phi_i psi and Phi_i (1 - psi) (III b), fit only the two new local
     models by WLS and compute the loss of the whole network (III c). The other leaves stay as they are.
IV.  Keep the best division (M -> M + 1) and go to II until the termination criterion holds.

A division is admissible when both new leaves carry a validity sum of at least ``min_samples_leaf`` (default
2 (p + 1)): a local model needs data. When the worst leaf has no admissible division, the next worst is divided
(the paper does not say what to do then; stopping would waste the rest of the model).

Steepness (eq. 13): the sigmoid's transition width is ``smoothness`` times the new hyper-rectangles' length on the
split axis (half the parent's), ``s = 1 / (smoothness * length)``: wide regions get soft splits, small ones sharp.
With the default 0.25 the validity of a child at its own centre is sigmoid(2) = 0.88.

Termination (``criterion``):

- ``"validation"`` (default): the last ``validation_fraction`` of the training rows is held out (time order is
  kept: for dynamic data a random hold-out would leak); the tree grows on the rest until ``max_leaves`` or
  ``patience`` divisions without a new best validation RMSE; the best network is kept, where a larger network
  counts as better only if it lowers the validation RMSE by ``min_improvement`` (relative, 0.5 %) or more;
- ``"aicc"``: all rows train; the corrected Akaike criterion
  ``AICc = N ln(SSE / N) + 2 n_eff + 2 n_eff (n_eff + 1) / (N - n_eff - 1)``, with the effective number of
  parameters ``n_eff = sum_i trace((R' Q_i R)^-1 R' Q_i^2 R)`` (the trace of the LMN's smoother matrix, Nelles
  2001, sec. 13.3), picks the network;
- ``"max_leaves"``: grow to ``max_leaves`` and keep that.

:func:`fit_hbt` holds the algorithm; :class:`online_lmn.estimator.LMNRegressor` wraps it for scikit-learn users.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .exceptions import ConfigurationError
from .network import LocalModelNetwork, Split, sigmoid
from .wls import DEFAULT_RIDGE, information_matrix, weighted_least_squares

__all__ = ["fit_hbt", "HBTHistory"]

# rows whose validity for the leaf being divided is below this do not change the loss: skip them (speed only)
ACTIVE_EPS = 1e-12


@dataclass
class HBTHistory:
    """One entry per network size M = 1, 2, ...: what the trainer saw."""

    n_leaves: list[int] = field(default_factory=list)
    train_rmse: list[float] = field(default_factory=list)
    validation_rmse: list[float] = field(default_factory=list)  # nan without a validation part
    aicc: list[float] = field(default_factory=list)
    effective_parameters: list[float] = field(default_factory=list)
    split_feature: list[int] = field(default_factory=list)  # axis of the division that made this size (-1 for M=1)
    selected: int = 1  # number of leaves of the network returned

    def as_dict(self) -> dict:
        """Plain data for JSON; NaN (a measure the criterion did not need) becomes None."""
        def clean(v):
            return [None if isinstance(x, float) and not np.isfinite(x) else x for x in v]
        out = {k: clean([float(x) for x in getattr(self, k)]) for k in ("train_rmse", "validation_rmse", "aicc",
                                                                      "effective_parameters")}
        out.update(n_leaves=[int(m) for m in self.n_leaves], split_feature=[int(a) for a in self.split_feature],
                   selected=int(self.selected))
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "HBTHistory":
        nan = float("nan")
        fields = {k: [nan if x is None else x for x in d.get(k, [])]
                  for k in ("train_rmse", "validation_rmse", "aicc", "effective_parameters")}
        return cls(n_leaves=list(d.get("n_leaves", [])), split_feature=list(d.get("split_feature", [])),
                   selected=int(d.get("selected", 1)), **fields)


def _design(z: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones(z.shape[0]), z])


def _effective_parameters(r: np.ndarray, phi: np.ndarray, ridge: float) -> float:
    """trace of the smoother matrix, sum_i trace(A_i^-1 R' Q_i^2 R)."""
    total = 0.0
    for i in range(phi.shape[1]):
        w = phi[:, i]
        a = information_matrix(r, w, ridge)  # the same regularised A_i the leaf's WLS solved with
        b = (r * (w * w)[:, None]).T @ r
        total += float(np.trace(np.linalg.solve(a, b)))
    return total


def _aicc(sse: float, n: int, n_eff: float) -> float:
    if n - n_eff - 1 <= 0 or sse <= 0:
        return float("inf")
    return n * np.log(sse / n) + 2 * n_eff + 2 * n_eff * (n_eff + 1) / (n - n_eff - 1)


class _Tree:
    """Mutable tree under construction, in scaled coordinates."""

    def __init__(self, p: int):
        self.p = p
        self.theta: list[np.ndarray] = []
        self.lower: list[np.ndarray] = []
        self.upper: list[np.ndarray] = []
        self.splits: list[Split] = []
        self.parent_ref: list[tuple[int, str] | None] = []  # where each leaf hangs: (split id, side)

    def to_network(self, offset, scale, names) -> LocalModelNetwork:
        return LocalModelNetwork(offset=offset.copy(), scale=scale.copy(), theta=np.array(self.theta),
                                 lower=np.array(self.lower), upper=np.array(self.upper),
                                 splits=[Split(s.feature, s.center, s.steepness, s.lower, s.upper)
                                         for s in self.splits],
                                 feature_names=list(names) if names is not None else None)


def fit_hbt(u: np.ndarray, y: np.ndarray, *, max_leaves: int = 10, smoothness: float = 0.25,
            criterion: str = "validation", validation_fraction: float = 0.2, patience: int = 3,
            min_improvement: float = 0.005, split_features=None, min_samples_leaf: float | None = None,
            ridge: float = DEFAULT_RIDGE, feature_names=None,
            allow_underdetermined: bool = False) -> tuple[LocalModelNetwork, HBTHistory]:
    """Grow a local model network by the HBT algorithm (steps I-IV, see the module docstring).

    Parameters
    ----------
    u : ndarray, shape (n, p)
        Inputs (regressors), physical units.
    y : ndarray, shape (n,)
        Target.
    max_leaves : int
        Largest number of local models.
    smoothness : float
        Transition width of a split relative to the new regions' length on the split axis.
    criterion : {"validation", "aicc", "max_leaves"}
    validation_fraction : float
        Share of the rows, taken from the end, held out with ``criterion="validation"``.
    patience : int
        Divisions without improvement of the criterion before growing stops.
    min_improvement : float
        With ``criterion="validation"``, a larger network is preferred only if it lowers the validation RMSE by at
        least this share (default 0.5 %) below the best smaller one: parsimony, since on noisy data many
        divisions improve the hold-out by less than its own sampling noise.
    split_features : sequence of int, optional
        Axes that may be divided (the partition space); all by default. Local models always use every input.
    min_samples_leaf : float, optional
        Least sum of validities a new leaf needs; default ``2 (p + 1)``.
    ridge : float
        Relative ridge of the local WLS (see :mod:`online_lmn.wls`).
    allow_underdetermined : bool
        Fit fewer rows than parameters (the ridge makes the solution unique) instead of raising.

    Returns
    -------
    network : LocalModelNetwork
    history : HBTHistory
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float).ravel()
    if u.ndim != 2 or u.shape[0] != y.shape[0]:
        raise ConfigurationError(f"u must be (n, p) and y (n,), got {u.shape} and {y.shape}")
    n, p = u.shape
    if criterion not in ("validation", "aicc", "max_leaves"):
        raise ConfigurationError(f"criterion must be 'validation', 'aicc' or 'max_leaves', got {criterion!r}")
    if int(max_leaves) < 1:
        raise ConfigurationError(f"max_leaves must be at least 1, got {max_leaves}")
    if not smoothness > 0:
        raise ConfigurationError(f"smoothness must be positive, got {smoothness}")
    if criterion == "validation" and not 0 < validation_fraction < 1:
        raise ConfigurationError(f"validation_fraction must be in (0, 1), got {validation_fraction}")
    axes = list(range(p)) if split_features is None else [int(a) for a in split_features]
    if any(not 0 <= a < p for a in axes):
        raise ConfigurationError(f"split_features {axes} out of range for {p} inputs")
    min_w = 2.0 * (p + 1) if min_samples_leaf is None else float(min_samples_leaf)

    if criterion == "validation":
        n_val = max(1, int(round(validation_fraction * n)))
        n_fit = n - n_val
    else:
        n_val, n_fit = 0, n
    if n_fit < p + 2 and not allow_underdetermined:
        raise ConfigurationError(f"{n_fit} training rows are too few for {p} inputs")

    # scaling from the rows that train (the validation part must not shape the partition)
    offset = u[:n_fit].min(axis=0)
    span = u[:n_fit].max(axis=0) - offset
    scale = np.where(span > 0, span, 1.0)
    z = (u - offset) / scale
    r_all = _design(z)
    r, yf = r_all[:n_fit], y[:n_fit]
    rv, yv, zv = r_all[n_fit:], y[n_fit:], z[n_fit:]

    # step I
    tree = _Tree(p)
    theta0, _ = weighted_least_squares(r, yf, np.ones(n_fit), ridge)
    tree.theta.append(theta0)
    tree.lower.append(np.zeros(p))
    tree.upper.append(np.ones(p))
    tree.parent_ref.append(None)
    phi = np.ones((n_fit, 1))
    phi_v = np.ones((n_val, 1))
    local = r @ np.array(tree.theta).T  # f_i on the training rows, (n_fit, M)
    local_v = rv @ np.array(tree.theta).T
    yhat = (phi * local).sum(axis=1)
    yhat_v = (phi_v * local_v).sum(axis=1)

    hist = HBTHistory()
    snapshots: list[LocalModelNetwork] = []

    def record(feature: int) -> None:
        sse = float(np.sum((yf - yhat) ** 2))
        n_eff = _effective_parameters(r, phi, ridge) if criterion == "aicc" else float("nan")
        hist.n_leaves.append(len(tree.theta))
        hist.train_rmse.append(float(np.sqrt(sse / n_fit)))
        hist.validation_rmse.append(float(np.sqrt(np.mean((yv - yhat_v) ** 2))) if n_val else float("nan"))
        hist.effective_parameters.append(n_eff)
        hist.aicc.append(_aicc(sse, n_fit, n_eff) if criterion == "aicc" else float("nan"))
        hist.split_feature.append(feature)
        snapshots.append(tree.to_network(offset, scale, feature_names))

    def chosen() -> int:
        """Index of the selected size: the smallest network whose criterion no larger one beats by the margin."""
        if criterion == "max_leaves":
            return len(hist.n_leaves) - 1
        best = 0
        if criterion == "validation":
            v = hist.validation_rmse
            for i in range(1, len(v)):
                if v[i] < v[best] * (1.0 - min_improvement):
                    best = i
        else:
            a = hist.aicc
            for i in range(1, len(a)):
                if a[i] < a[best]:
                    best = i
        return best

    record(-1)
    unsplittable: set[int] = set()
    while len(tree.theta) < max_leaves:
        # step II: worst leaf by local loss
        e2 = (yf - yhat) ** 2
        loss = phi.T @ e2
        order = [int(i) for i in np.argsort(-loss, kind="stable") if int(i) not in unsplittable]
        best, leaf = None, -1
        for leaf in order:
            best = _best_division(leaf, tree, z[:n_fit], r, yf, yhat, phi, local, axes, smoothness, min_w, ridge)
            if best is not None:
                break
            unsplittable.add(leaf)
        if best is None:
            break
        # step IV: apply the division of `leaf`
        feature, center, steep, theta_lo, theta_up = best
        j = len(tree.splits)
        new = len(tree.theta)
        ref = tree.parent_ref[leaf]
        lo_b, up_b = tree.lower[leaf], tree.upper[leaf]
        upper_lo = lo_b.copy()
        upper_lo[feature] = center
        lower_up = up_b.copy()
        lower_up[feature] = center
        # the divided leaf keeps its index as the lower child; the upper child is appended
        tree.splits.append(Split(feature, center, steep, lower=~leaf, upper=~new))
        if ref is not None:
            sid, side = ref
            setattr(tree.splits[sid], side, j)
        tree.parent_ref[leaf] = (j, "lower")
        tree.parent_ref.append((j, "upper"))
        tree.theta[leaf] = theta_lo
        tree.theta.append(theta_up)
        tree.upper[leaf] = lower_up
        tree.lower.append(upper_lo)
        tree.upper.append(up_b.copy())
        psi = sigmoid(steep * (z[:n_fit, feature] - center))
        psi_v = sigmoid(steep * (zv[:, feature] - center))
        parent, parent_v = phi[:, leaf].copy(), phi_v[:, leaf].copy()
        phi[:, leaf] = parent * (1.0 - psi)
        phi = np.column_stack([phi, parent * psi])
        phi_v[:, leaf] = parent_v * (1.0 - psi_v)
        phi_v = np.column_stack([phi_v, parent_v * psi_v])
        local[:, leaf] = r @ theta_lo
        local = np.column_stack([local, r @ theta_up])
        local_v[:, leaf] = rv @ theta_lo
        local_v = np.column_stack([local_v, rv @ theta_up])
        yhat = (phi * local).sum(axis=1)
        yhat_v = (phi_v * local_v).sum(axis=1)
        unsplittable.clear()
        record(feature)
        if criterion != "max_leaves" and len(hist.n_leaves) - 1 - chosen() >= patience:
            break

    sel = chosen()
    hist.selected = hist.n_leaves[sel]
    return snapshots[sel], hist


def _best_division(leaf, tree, z, r, y, yhat, phi, local, axes, smoothness, min_w, ridge):
    """Step III for one leaf: the division of least global loss, or None if no division is admissible."""
    parent = phi[:, leaf]
    act = np.flatnonzero(parent > ACTIVE_EPS)
    if act.size < 2 * (r.shape[1] + 1):
        return None
    pa, ra, ya, za = parent[act], r[act], y[act], z[act]
    rest = yhat[act] - pa * local[act, leaf]  # the network without the leaf being divided
    lo_b, up_b = tree.lower[leaf], tree.upper[leaf]
    best = None
    best_loss = np.inf
    for a in axes:
        length = 0.5 * (up_b[a] - lo_b[a])
        if length <= 1e-9:
            continue
        center = lo_b[a] + length
        steep = 1.0 / (smoothness * length)
        psi = sigmoid(steep * (za[:, a] - center))  # III a
        w_up = pa * psi  # III b
        w_lo = pa - w_up
        if w_up.sum() < min_w or w_lo.sum() < min_w:
            continue
        th_lo, _ = weighted_least_squares(ra, ya, w_lo, ridge)  # III c: only the two new local models
        th_up, _ = weighted_least_squares(ra, ya, w_up, ridge)
        pred = rest + w_lo * (ra @ th_lo) + w_up * (ra @ th_up)
        loss = float(np.sum((ya - pred) ** 2))  # rows outside `act` are unchanged: same ranking
        if loss < best_loss:
            best_loss = loss
            best = (a, float(center), float(steep), th_lo, th_up)
    return best
