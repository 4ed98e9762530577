"""Hierarchical binary tree (HBT) training of a local model network, the seed paper's steps I-IV.

I.   One global linear model, Phi_1 = 1, fitted by weighted least squares (eq. 4).
II.  The worst leaf: the largest local loss ``sum_n Phi_i(u_n) e_n^2``, with e the error of the whole network.
III. Every division of that leaf: on each allowed axis, at each candidate position; for each candidate build psi and
     1 - psi (III a), the children's validities Phi_i psi and Phi_i (1 - psi) (III b), fit only the two new local
     models by WLS and compute the loss of the whole network (III c). The other leaves stay as they are.
IV.  Keep the best division (M -> M + 1) and go to II until the termination criterion holds.

Candidate positions (``divisions``): ``"half"`` is the paper's, the centre of the leaf's hyper-rectangle on the
axis; ``"quantiles"`` adds the validity-weighted quartiles of the leaf's data on the axis, so that a split can
follow where the data and the nonlinearity are (a tyre saturates at the edge of the data, not half-way through
an empty range). A division is admissible when both new leaves carry a validity sum of at least
``min_samples_leaf`` (default :data:`MIN_SAMPLES_PER_PARAMETER` times the p + 1 parameters of a local model): a local
model needs data. When the worst leaf has no admissible division, the next worst is divided (the paper does not say
what to do then; stopping would waste the rest of the model).

Steepness (eq. 13): the sigmoid's transition width is ``smoothness`` times the smaller new hyper-rectangle's length
on the split axis (half the parent's when halving), ``s = 1 / (smoothness * length)``: wide regions get soft
splits, small ones sharp. With the default 0.25 the validity of a child at its own centre is sigmoid(2) = 0.88.

Local models: plain WLS (eq. 4), or, with ``ar_part``, WLS whose autoregressive coefficients are kept inside the
disc ``rho_max`` (:func:`online_lmn.stability.stable_wls`), so every leaf the tree ever holds is stable.

Termination (``criterion``):

- ``"validation"`` (default): the last ``validation_fraction`` of the training rows is held out (time order is
  kept: for dynamic data a random hold-out would leak); the tree grows on the rest until ``max_leaves`` or
  ``patience`` divisions without a new best validation score; the best network is kept, where a larger network
  counts as better only if it lowers the score by ``min_improvement`` (relative, 0.5 %) or more. The score is the
  one-step RMSE on the hold-out, or ``validation_score(network)`` if given (the identifier passes the hold-out's
  free-run error there, so that the tree's size is chosen for what a virtual sensor does);
- ``"aicc"``: all rows train; the corrected Akaike criterion
  ``AICc = N ln(SSE / N) + 2 n_eff + 2 n_eff (n_eff + 1) / (N - n_eff - 1)``, with the effective number of
  parameters ``n_eff = sum_i trace((R' Q_i R)^-1 R' Q_i^2 R)`` (the trace of the LMN's smoother matrix, Nelles
  2001, sec. 13.3), picks the network;
- ``"max_leaves"``: grow to ``max_leaves`` and keep that.

V.   (Not the paper's; ``refit=True``.) With a hold-out, the selected network's local models are re-estimated by
     the same WLS on every row, the hold-out's too, with the partition kept as grown (:func:`refit_leaves`). The
     hold-out has chosen the size; its rows are a drive's latest, and a model that never learns from them misses
     whatever changed last. The identifier does this when it trains for free run (see
     :class:`~online_lmn.identifier.VehicleIdentifier`).

:func:`fit_hbt` holds the algorithm; :class:`online_lmn.estimator.LMNRegressor` wraps it for scikit-learn users.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .exceptions import ConfigurationError
from .network import LocalModelNetwork, Split, splitting_function
from .stability import ARPart, stable_wls
from .wls import DEFAULT_RIDGE, global_least_squares, information_matrix, weighted_least_squares

__all__ = ["fit_hbt", "HBTHistory", "validation_rows", "DIVISIONS", "globally_estimated"]

# rows whose validity for the leaf being divided is below this do not change the loss: skip them (speed only)
ACTIVE_EPS = 1e-12
DIVISIONS = ("half", "quantiles")
QUANTILES = (0.25, 0.5, 0.75)
CRITERIA = ("validation", "aicc", "max_leaves")

MIN_SAMPLES_PER_PARAMETER = 5.0
"""A new leaf's least validity sum, per parameter of its local model (``min_samples_leaf``'s default).

A leaf fitted on a couple of rows per parameter matches its own data and little else: the outer leaves, where the
tyres work hardest and the data thins out, then extrapolate with slopes of no meaning, which a virtual sensor
integrates. With 2 per parameter (the previous default), on the development drives (seeds 1000-1009 of
``bench/virtual_sensor.py``), the worst two virtual sensors were ``rwd/city/1007`` ay at 2.29 x the single-track
model's error (its outer leaf, fitted on the training part's few hard turns, met a test part that turns harder) and
``v70/limit/1009`` yaw rate at 1.46 x (the high-ay leaf had learned the training part's slides at the limit). With 5
they are 0.85 and 0.58 x, no saturating drive's virtual sensor is worse than 0.93 x the single-track model's, and
the geometric means of the virtual sensors fall 1.0 % (ay), 1.0 % (yaw rate) and 0.6 % (vx); 65 of 82
saturating drive-outputs are within half the single-track model against 66. (8 per parameter: 67 of 82, but one
``city`` yaw rate 3.6 times worse.) On the check drives nobody tuned on (seeds 0-19 and the real logs): ay 0.6 % and
the yaw rate 1.3 % lower, vx 2.4 % higher (a virtual sensor that drifts by tens of sigma either way), 136 of 162
saturating drive-outputs within half the single-track model against 135, the tables of ``online-lmn demo``
unchanged; see ``bench/virtual_sensor_history.md``."""


@dataclass
class HBTHistory:
    """One entry per network size M = 1, 2, ...: what the trainer saw."""

    n_leaves: list[int] = field(default_factory=list)
    train_rmse: list[float] = field(default_factory=list)
    validation_rmse: list[float] = field(default_factory=list)  # the validation score; nan without a hold-out
    aicc: list[float] = field(default_factory=list)
    effective_parameters: list[float] = field(default_factory=list)
    split_feature: list[int] = field(default_factory=list)  # axis of the division that made this size (-1 for M=1)
    selected: int = 1  # number of leaves of the network returned
    networks: list = field(default_factory=list, repr=False)  # every size's network (not saved with the model)

    def append(self, net, feature: int, fit, score: float, aicc_ridge: float | None) -> None:
        """Record the network of the next size: ``feature`` the axis of the division that made it, ``fit`` its
        training rows (``_Rows``), ``score`` its validation score; with ``aicc_ridge`` its AICc too."""
        n_fit = len(fit.y)
        sse = float(np.sum((fit.y - fit.yhat) ** 2))
        n_eff = _effective_parameters(fit.r, fit.phi, aicc_ridge) if aicc_ridge is not None else float("nan")
        self.n_leaves.append(net.n_leaves)
        self.train_rmse.append(float(np.sqrt(sse / n_fit)))
        self.validation_rmse.append(score)
        self.effective_parameters.append(n_eff)
        self.aicc.append(_aicc(sse, n_fit, n_eff) if aicc_ridge is not None else float("nan"))
        self.split_feature.append(feature)
        self.networks.append(net)

    @property
    def selected_index(self) -> int:
        """Position of the selected size in the per-size lists."""
        return self.n_leaves.index(self.selected)

    @property
    def selected_network(self):
        """The selected size's network as grown (before any refit, step V)."""
        return self.networks[self.selected_index]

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


def validation_rows(n: int, criterion: str, validation_fraction: float) -> int:
    """How many of ``n`` rows, counted from the end, :func:`fit_hbt` holds out for validation."""
    return max(1, int(round(validation_fraction * n))) if criterion == "validation" else 0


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


@dataclass
class _Division:
    feature: int
    center: float
    steepness: float
    theta_lower: np.ndarray
    theta_upper: np.ndarray


class _Tree:
    """Mutable tree under construction, in scaled coordinates."""

    def __init__(self, p: int, theta0: np.ndarray):
        self.theta = [theta0]
        self.lower = [np.zeros(p)]
        self.upper = [np.ones(p)]
        self.splits: list[Split] = []
        self.parent: list[tuple[int, bool] | None] = [None]  # where each leaf hangs: (split id, is upper child)

    @property
    def n_leaves(self) -> int:
        return len(self.theta)

    def divide(self, leaf: int, d: _Division) -> int:
        """Step IV: the leaf keeps its index as the lower child; the upper child is appended (its index returned)."""
        j, new = len(self.splits), len(self.theta)
        self.splits.append(Split(d.feature, d.center, d.steepness, lower=~leaf, upper=~new))
        ref = self.parent[leaf]
        if ref is not None:  # the split that pointed at the leaf now points at the new split
            sid, is_upper = ref
            if is_upper:
                self.splits[sid].upper = j
            else:
                self.splits[sid].lower = j
        self.parent[leaf] = (j, False)
        self.parent.append((j, True))
        upper_lower = self.lower[leaf].copy()
        upper_lower[d.feature] = d.center
        lower_upper = self.upper[leaf].copy()
        lower_upper[d.feature] = d.center
        self.lower.append(upper_lower)
        self.upper.append(self.upper[leaf].copy())
        self.upper[leaf] = lower_upper
        self.theta[leaf] = d.theta_lower
        self.theta.append(d.theta_upper)
        return new

    def to_network(self, offset, scale, names) -> LocalModelNetwork:
        return LocalModelNetwork(offset=offset.copy(), scale=scale.copy(), theta=np.array(self.theta),
                                 lower=np.array(self.lower), upper=np.array(self.upper),
                                 splits=[Split(s.feature, s.center, s.steepness, s.lower, s.upper)
                                         for s in self.splits],
                                 feature_names=list(names) if names is not None else None)


class _Rows:
    """A set of rows (the fit part or the hold-out) with the validities and local outputs of the current tree."""

    def __init__(self, z: np.ndarray, y: np.ndarray, theta0: np.ndarray):
        self.z, self.y = z, y
        self.r = _design(z)
        self.phi = np.ones((len(y), 1))
        self.local = (self.r @ theta0)[:, None]  # f_i on the rows, (n, M)
        self.yhat = self.local[:, 0].copy()

    def divide(self, leaf: int, d: _Division) -> None:
        psi = splitting_function(self.z[:, d.feature], d.center, d.steepness)  # eq. 13
        parent = self.phi[:, leaf].copy()
        self.phi[:, leaf] = parent * (1.0 - psi)  # eqs. 7-11: the children's validities
        self.phi = np.column_stack([self.phi, parent * psi])
        self.local[:, leaf] = self.r @ d.theta_lower
        self.local = np.column_stack([self.local, self.r @ d.theta_upper])
        self.yhat = (self.phi * self.local).sum(axis=1)

    def rmse(self) -> float:
        return float(np.sqrt(np.mean((self.y - self.yhat) ** 2))) if len(self.y) else float("nan")


def _check(u, y, max_leaves, smoothness, criterion, validation_fraction, split_features, divisions):
    if u.ndim != 2 or u.shape[0] != y.shape[0]:
        raise ConfigurationError(f"u must be (n, p) and y (n,), got {u.shape} and {y.shape}")
    if criterion not in CRITERIA:
        raise ConfigurationError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    if int(max_leaves) < 1:
        raise ConfigurationError(f"max_leaves must be at least 1, got {max_leaves}")
    if not smoothness > 0:
        raise ConfigurationError(f"smoothness must be positive, got {smoothness}")
    if criterion == "validation" and not 0 < validation_fraction < 1:
        raise ConfigurationError(f"validation_fraction must be in (0, 1), got {validation_fraction}")
    if divisions not in DIVISIONS:
        raise ConfigurationError(f"divisions must be one of {DIVISIONS}, got {divisions!r}")
    p = u.shape[1]
    axes = list(range(p)) if split_features is None else [int(a) for a in split_features]
    if any(not 0 <= a < p for a in axes):
        raise ConfigurationError(f"split_features {axes} out of range for {p} inputs")
    return axes


def unit_box(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offset and scale that map each column of ``u`` onto [0, 1] (a constant column: scale 1), the partition
    space of eqs. 7-11."""
    offset = u.min(axis=0)
    span = u.max(axis=0) - offset
    return offset, np.where(span > 0, span, 1.0)


class _LocalFit:
    """Step III's estimator of a new leaf: weighted least squares (eq. 4) with a small ridge towards zero, or with
    ``shrinkage`` towards its parent's parameters; with an AR part, constrained to be stable (``stable_wls``)."""

    def __init__(self, ridge: float, shrinkage: float, ar_part, scale: np.ndarray, rho_max: float):
        self.ridge, self.shrinkage, self.ar_part, self.scale, self.rho_max = ridge, shrinkage, ar_part, scale, rho_max

    def __call__(self, r: np.ndarray, y: np.ndarray, w: np.ndarray, parent: np.ndarray | None = None) -> np.ndarray:
        rg, prior = (self.shrinkage, parent) if self.shrinkage > 0 and parent is not None else (self.ridge, None)
        if self.ar_part is None or self.ar_part.order == 0:
            return weighted_least_squares(r, y, w, rg, prior)[0]
        return stable_wls(r, y, w, self.ar_part, self.scale, self.rho_max, rg, prior)[0]


def fit_hbt(u: np.ndarray, y: np.ndarray, *, max_leaves: int = 10, smoothness: float = 0.25,
            criterion: str = "validation", validation_fraction: float = 0.2, patience: int = 3,
            min_improvement: float = 0.005, split_features=None, min_samples_leaf: float | None = None,
            ridge: float = DEFAULT_RIDGE, feature_names=None, allow_underdetermined: bool = False,
            divisions: str = "half", ar_part=None, rho_max: float = 1.0, shrinkage: float = 0.0,
            validation_score=None, n_validation: int | None = None,
            refit: bool = False) -> tuple[LocalModelNetwork, HBTHistory]:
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
        Transition width of a split relative to the smaller new region's length on the split axis.
    criterion : {"validation", "aicc", "max_leaves"}
    validation_fraction : float
        Share of the rows, taken from the end, held out with ``criterion="validation"``.
    patience : int
        Divisions without improvement of the criterion before growing stops.
    min_improvement : float
        With ``criterion="validation"``, a larger network is preferred only if it lowers the validation score by
        at least this share (default 0.5 %) below the best smaller one: parsimony, since on noisy data many
        divisions improve the hold-out by less than its own sampling noise.
    split_features : sequence of int, optional
        Axes that may be divided (the partition space); all by default. Local models always use every input.
    min_samples_leaf : float, optional
        Least sum of validities a new leaf needs; default :data:`MIN_SAMPLES_PER_PARAMETER` ``(p + 1)``.
    ridge : float
        Relative ridge of the local WLS (see :mod:`online_lmn.wls`).
    allow_underdetermined : bool
        Fit fewer rows than parameters (the ridge makes the solution unique) instead of raising.
    divisions : {"half", "quantiles"}
        Candidate split positions (see the module docstring).
    ar_part : online_lmn.stability.ARPart, optional
        Inputs that are past values of y itself; every local model keeps their coefficients' spectral radius at
        most ``rho_max``.
    shrinkage : float
        Relative ridge that pulls each new leaf's slopes towards the parameters of the leaf it divides (instead of
        the tiny ridge ``ridge`` towards zero): directions the new leaf's data hardly excite inherit the parent's
        values rather than noise (0: plain WLS, the paper's).
    validation_score : callable(LocalModelNetwork) -> float, optional
        Replaces the hold-out's one-step RMSE as the validation score (``criterion="validation"``).
    n_validation : int, optional
        How many rows, at the end, are the hold-out (default from ``validation_fraction``): for rows stacked from
        several drives, each drive's own last part (see :class:`~online_lmn.identifier.VehicleIdentifier`).
    refit : bool
        With a hold-out, re-estimate the selected network's local models on every row, the hold-out too (step V,
        :func:`refit_leaves`). By default they stay as grown, fitted on the rows before the hold-out.

    Returns
    -------
    network : LocalModelNetwork
    history : HBTHistory
        Including every size's network as grown, before any refit (``history.networks``).
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float).ravel()
    axes = _check(u, y, max_leaves, smoothness, criterion, validation_fraction, split_features, divisions)
    n, p = u.shape
    min_w = MIN_SAMPLES_PER_PARAMETER * (p + 1) if min_samples_leaf is None else float(min_samples_leaf)
    n_val = validation_rows(n, criterion, validation_fraction) if n_validation is None or criterion != "validation" \
        else int(n_validation)
    n_fit = n - n_val
    if n_fit < p + 2 and not allow_underdetermined:
        raise ConfigurationError(f"{n_fit} training rows are too few for {p} inputs")

    offset, scale = unit_box(u[:n_fit])  # from the rows that train: the hold-out must not shape the partition
    z = (u - offset) / scale

    local_fit = _LocalFit(ridge, shrinkage, ar_part, scale, rho_max)
    fit = _Rows(z[:n_fit], y[:n_fit], np.zeros(p + 1))
    theta0 = local_fit(fit.r, fit.y, np.ones(n_fit))  # step I
    fit = _Rows(z[:n_fit], y[:n_fit], theta0)
    hold = _Rows(z[n_fit:], y[n_fit:], theta0)
    tree = _Tree(p, theta0)
    hist = HBTHistory()

    def record(feature: int) -> None:
        net = tree.to_network(offset, scale, feature_names)
        score = (float(validation_score(net)) if validation_score is not None else hold.rmse()) if n_val else \
            float("nan")
        hist.append(net, feature, fit, score, ridge if criterion == "aicc" else None)

    record(-1)
    while tree.n_leaves < max_leaves:
        found = _divide_worst(tree, fit, axes, smoothness, min_w, divisions, local_fit)  # steps II, III
        if found is None:
            break
        leaf, division = found
        tree.divide(leaf, division)  # step IV
        fit.divide(leaf, division)
        hold.divide(leaf, division)
        record(division.feature)
        if criterion != "max_leaves" and len(hist.n_leaves) - 1 - _selected(hist, criterion, min_improvement) \
                >= patience:
            break
    sel = _selected(hist, criterion, min_improvement)
    hist.selected = hist.n_leaves[sel]
    net = hist.networks[sel]
    if refit and n_val:
        net = refit_leaves(net, z, y, local_fit)  # step V
    return net, hist


def refit_leaves(net: LocalModelNetwork, z: np.ndarray, y: np.ndarray, local_fit) -> LocalModelNetwork:
    """Step V: the selected network's local models re-estimated by WLS (eq. 4, the leaves' own estimator
    ``local_fit``, a ``_LocalFit``) on the scaled rows ``z`` with the network's validities as weights; the
    partition (splits, scaling) is kept. With ``shrinkage`` each leaf is pulled towards its own parameters as
    grown."""
    r = _design(z)
    phi = net.validity_scaled(z)
    theta = np.array([local_fit(r, y, phi[:, i], net.theta[i]) for i in range(net.n_leaves)])
    return net.with_theta(theta)


def globally_estimated(net: LocalModelNetwork, u: np.ndarray, y: np.ndarray, ar_part: ARPart) -> LocalModelNetwork:
    """``net`` with its leaves' parameters re-estimated jointly on the blended output over the rows ``u``, ``y``
    (global estimation, :func:`~online_lmn.wls.global_least_squares`), all but the autoregressive part: each leaf's
    own-lag coefficients keep their values (stable, :mod:`online_lmn.stability`, as fitted), so the network stays
    stable by construction and nothing needs projecting. The partition is kept."""
    free = np.ones(net.theta.shape[1], dtype=bool)
    free[[1 + j for j in ar_part.columns if j >= 0]] = False
    z = net.transform(u)
    return net.with_theta(global_least_squares(_design(z), net.validity_scaled(z), y, net.theta, free))


def _selected(hist: HBTHistory, criterion: str, min_improvement: float) -> int:
    """Index of the selected size: the smallest network whose criterion no larger one beats (by the margin)."""
    if criterion == "max_leaves":
        return len(hist.n_leaves) - 1
    values, margin = (hist.validation_rmse, min_improvement) if criterion == "validation" else (hist.aicc, 0.0)
    best = 0
    for i in range(1, len(values)):
        if values[i] < values[best] * (1.0 - margin):
            best = i
    return best


def _divide_worst(tree, fit, axes, smoothness, min_w, divisions, local_fit):
    """Step II (the worst leaf by local loss, else the next worst with an admissible division) and step III."""
    loss = fit.phi.T @ ((fit.y - fit.yhat) ** 2)
    for leaf in np.argsort(-loss, kind="stable"):
        best = _best_division(int(leaf), tree, fit, axes, smoothness, min_w, divisions, local_fit)
        if best is not None:
            return int(leaf), best
    return None


def _candidates(lo: float, hi: float, za: np.ndarray, w: np.ndarray, divisions: str) -> list[float]:
    """Split positions on one axis of a leaf's box [lo, hi]: its centre, and for ``quantiles`` the weighted
    quartiles of the leaf's data, each leaving both children at least a tenth of the box."""
    centre = 0.5 * (lo + hi)
    out = [centre]
    if divisions == "quantiles" and za.size:
        order = np.argsort(za, kind="stable")
        cw = np.cumsum(w[order])
        for q in QUANTILES:
            c = float(za[order[min(np.searchsorted(cw, q * cw[-1]), za.size - 1)]])
            if lo + 0.1 * (hi - lo) <= c <= hi - 0.1 * (hi - lo) and all(abs(c - o) > 1e-3 * (hi - lo) for o in out):
                out.append(c)
    return out


def _best_division(leaf, tree, fit, axes, smoothness, min_w, divisions, local_fit):
    """Step III for one leaf: the division of least global loss, or None if no division is admissible."""
    parent = fit.phi[:, leaf]
    act = np.flatnonzero(parent > ACTIVE_EPS)
    if act.size < 2 * (fit.r.shape[1] + 1):
        return None
    pa, ra, ya, za = parent[act], fit.r[act], fit.y[act], fit.z[act]
    rest = fit.yhat[act] - pa * fit.local[act, leaf]  # the network without the leaf being divided
    lo_b, up_b = tree.lower[leaf], tree.upper[leaf]
    best, best_loss = None, np.inf
    for a in axes:
        if up_b[a] - lo_b[a] <= 2e-9:
            continue
        for center in _candidates(lo_b[a], up_b[a], za[:, a], pa, divisions):
            length = min(center - lo_b[a], up_b[a] - center)
            steep = 1.0 / (smoothness * length)
            psi = splitting_function(za[:, a], center, steep)  # III a
            w_up = pa * psi  # III b
            w_lo = pa - w_up
            if w_up.sum() < min_w or w_lo.sum() < min_w:
                continue
            parent_theta = tree.theta[leaf]
            th_lo = local_fit(ra, ya, w_lo, parent_theta)  # III c: only the two new local models
            th_up = local_fit(ra, ya, w_up, parent_theta)
            pred = rest + w_lo * (ra @ th_lo) + w_up * (ra @ th_up)
            loss = float(np.sum((ya - pred) ** 2))  # rows outside `act` are unchanged: same ranking
            if loss < best_loss:
                best_loss = loss
                best = _Division(a, float(center), float(steep), th_lo, th_up)
    return best
