"""Excitation monitor for conditional updating (Astrom & Wittenmark, *Adaptive Control*, 2nd ed., sec. 11.2).

An exponentially weighted mean and variance (memory ``1 / (1 - lambda)``) of a vector of scaled input regressors;
a network may learn only while the summed variance of *its* inputs reaches a threshold. Without excitation there
is nothing to learn, and the sensor noise on the output lags would pull the parameters towards a noise regression
(errors in variables) while the estimate itself looks fine. O(1) state; nothing here does I/O.
"""

from __future__ import annotations

import numpy as np

from . import kernels

__all__ = ["ExcitationMonitor"]


class ExcitationMonitor:
    """``mean_``, ``var_`` of ``n`` signals; ``onehot`` (groups, n) sums them per group (network)."""

    def __init__(self, onehot: np.ndarray):
        self.onehot = np.asarray(onehot, dtype=float)
        n = self.onehot.shape[1]
        self.mean_ = np.zeros(n)
        self.var_ = np.zeros(n)
        self.seen_ = False  # the mean starts at the first sample, the variance at zero
        self._group = np.argmax(self.onehot, axis=0).astype(np.intp) if n else np.zeros(0, dtype=np.intp)
        self._compiled = kernels.enabled() and bool(((self.onehot == 0) | (self.onehot == 1)).all()
                                                     and (self.onehot.sum(axis=0) == 1).all())
        self._kernels = kernels.compiled() if self._compiled else None
        self._excited = np.zeros(self.onehot.shape[0], dtype=bool)  # written by the compiled call

    def update(self, z: np.ndarray, lam: float) -> None:
        """One sample ``z`` (n,) of valid inputs."""
        if not self.seen_:
            self.mean_ = z.copy()
            self.seen_ = True
        d = z - self.mean_
        self.mean_ = self.mean_ + (1.0 - lam) * d
        self.var_ = lam * (self.var_ + (1.0 - lam) * d * d)

    def observe(self, z_all: np.ndarray, idx: np.ndarray, valid: bool, lam: float, threshold: float) -> list:
        """:meth:`update` with the sample ``z_all[idx]`` if it is ``valid`` (else no sample this tick), then
        :meth:`excited` (one compiled call when :mod:`online_lmn.kernels` is enabled and every signal belongs to
        one group)."""
        if not self._compiled or not self.seen_:
            if valid:
                self.update(z_all[idx], lam)
            return self.excited(threshold)
        self._kernels.excitation(z_all, idx, self.mean_, self.var_, float(lam), self._group, float(threshold), valid,
                                 self._excited)
        return self._excited.tolist()

    def excited(self, threshold: float) -> list:
        """Per group: is the summed variance of its signals at least ``threshold``?"""
        return (self.onehot @ self.var_ >= threshold).tolist()
