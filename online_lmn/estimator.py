"""A scikit-learn-compatible regressor around :func:`online_lmn.hbt.fit_hbt`.

It follows scikit-learn's estimator contract (``__init__`` stores hyperparameters as given, ``fit`` validates and
learns attributes ending in ``_``, ``predict`` does not mutate) without needing scikit-learn at run time. When
scikit-learn is installed, the class derives from its ``BaseEstimator`` and ``RegressorMixin`` (so ``clone``,
pipelines, grid search and ``check_estimator`` work); otherwise from a small stand-in with the same
``get_params`` / ``set_params`` / ``score``.
"""

from __future__ import annotations

import numpy as np

from .exceptions import NotFittedError
from .hbt import fit_hbt

__all__ = ["LMNRegressor"]

try:  # pragma: no cover - depends on the environment
    from sklearn.base import BaseEstimator as _Base
    from sklearn.base import RegressorMixin as _Mixin
    from sklearn.exceptions import NotFittedError as _SklearnNotFitted
    from sklearn.utils.validation import validate_data as _validate_data
    _HAVE_SKLEARN = True

    class _NotFitted(NotFittedError, _SklearnNotFitted):
        """online_lmn's NotFittedError that scikit-learn's tools recognise as theirs too."""
except ImportError:  # pragma: no cover
    _HAVE_SKLEARN = False
    _validate_data = None
    _NotFitted = NotFittedError

    from .params import Hyperparameters as _Base  # the same get_params / set_params / clone contract

    class _Mixin:
        def score(self, X, y, sample_weight=None):
            y = np.asarray(y, dtype=float)
            res = np.sum((y - self.predict(X)) ** 2)
            tot = np.sum((y - y.mean()) ** 2)
            return 1.0 - res / tot if tot > 0 else 0.0


def _check_array(x, name="X", n_features=None):
    """The fallback of scikit-learn's ``validate_data`` when it is not installed: a finite 2-D float array."""
    if np.iscomplexobj(x):
        raise ValueError(f"{name}: complex data not supported")
    try:
        x = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: could not convert data to float: {err}") from err
    if x.ndim != 2:
        raise ValueError(f"Expected 2D array, got {x.ndim}D array instead: reshape your data")
    if x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name}: found array with {x.shape[0]} sample(s) and {x.shape[1]} feature(s); "
                         "a minimum of 1 is required")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: Input contains NaN or infinity")
    if n_features is not None and x.shape[1] != n_features:
        raise ValueError(f"X has {x.shape[1]} features, but LMNRegressor is expecting {n_features} features "
                         "as input")
    return x


class LMNRegressor(_Mixin, _Base):
    """Local model network grown by the HBT algorithm, for static regression ``y = f(X)``.

    Parameters
    ----------
    max_leaves, smoothness, criterion, validation_fraction, patience, min_improvement, split_features,
    min_samples_leaf, ridge
        See :func:`online_lmn.hbt.fit_hbt`.

    Attributes
    ----------
    network_ : LocalModelNetwork
    history_ : HBTHistory
    n_features_in_ : int
    n_leaves_ : int

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, (500, 2))
    >>> y = np.where(X[:, 0] > 0, 3 * X[:, 1], -X[:, 1])
    >>> model = LMNRegressor(max_leaves=4, criterion="max_leaves").fit(X, y)
    >>> model.n_leaves_, model.network_.splits[0].feature
    (4, 0)
    """

    def __init__(self, max_leaves=10, smoothness=0.25, criterion="validation", validation_fraction=0.2,
                 patience=3, min_improvement=0.005, split_features=None, min_samples_leaf=None, ridge=1e-8):
        self.max_leaves = max_leaves
        self.smoothness = smoothness
        self.criterion = criterion
        self.validation_fraction = validation_fraction
        self.patience = patience
        self.min_improvement = min_improvement
        self.split_features = split_features
        self.min_samples_leaf = min_samples_leaf
        self.ridge = ridge

    def fit(self, X, y):
        if _HAVE_SKLEARN:  # scikit-learn's own validation, so messages and conventions match its ecosystem
            X, y = _validate_data(self, X, y, y_numeric=True, dtype=float)
        else:
            X = _check_array(X)
            y = np.asarray(y)
            if y.ndim == 2 and y.shape[1] == 1:
                y = y.ravel()
            if y.ndim != 1:
                raise ValueError(f"y must be one-dimensional, got shape {y.shape}")
            y = _check_array(y.reshape(-1, 1), "y").ravel()
            if y.shape[0] != X.shape[0]:
                raise ValueError(f"X and y have inconsistent numbers of samples: {X.shape[0]} and {y.shape[0]}")
        n, p = X.shape
        if n < 2:
            raise ValueError(f"LMNRegressor needs more than 1 sample (n_samples = {n})")
        criterion, max_leaves = self.criterion, self.max_leaves
        if criterion == "validation" and n * (1 - self.validation_fraction) < 2 * (p + 2):
            criterion = "max_leaves"  # too few rows to hold any out: no division would be admissible anyway
        if n < p + 2:  # fewer rows than parameters: one ridge-regularised linear model
            criterion, max_leaves = "max_leaves", 1
        self.network_, self.history_ = fit_hbt(
            X, y, max_leaves=max_leaves, smoothness=self.smoothness, criterion=criterion,
            validation_fraction=self.validation_fraction, patience=self.patience,
            min_improvement=self.min_improvement, split_features=self.split_features,
            min_samples_leaf=self.min_samples_leaf, ridge=self.ridge, allow_underdetermined=True)
        self.n_features_in_ = p
        self.n_leaves_ = self.network_.n_leaves
        return self

    def predict(self, X):
        if not hasattr(self, "network_"):  # online_lmn.NotFittedError, with or without scikit-learn (also its)
            raise _NotFitted(f"This {type(self).__name__} instance is not fitted yet. Call 'fit' with "
                             "appropriate arguments before using this estimator.")
        if _HAVE_SKLEARN:
            X = _validate_data(self, X, reset=False, dtype=float)
        else:
            X = _check_array(X, n_features=self.n_features_in_)
        return self.network_.predict(X)
