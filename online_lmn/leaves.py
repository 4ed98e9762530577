"""The leaves' recursive estimators: what the online learner learns, and the one update it makes.

Every leaf of every network (stacked by :class:`~online_lmn.stack.NetworkStack`) carries its local model's
parameters theta_i and covariance P_i, seeded from the offline fit (:func:`~online_lmn.rls.seed_covariance`). An
update is, for the active leaves (validity at least the activity threshold, in a network that may learn at this
tick):

1. validity-weighted RLS (:func:`~online_lmn.rls.rls_step`, forgetting ``lambda_i = 1 - (1 - lambda) Phi_i``, the
   trace bound);
2. a non-finite result discards the whole update of that leaf's network (never expected; counted);
3. a leaf whose autoregressive part the update would make unstable is projected back onto the stable disc
   (:func:`~online_lmn.stability.project_posterior`), flagged and counted.

With :mod:`online_lmn.kernels` enabled (numba installed) the three run as one compiled loop
(:func:`online_lmn.kernels.rls`), with the same results to rounding. State is O(1) per leaf. Nothing here does
I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import kernels
from .rls import MIN_NOISE_VAR, rls_step, seed_covariance
from .stability import project_posterior, unstable_rows

__all__ = ["LeafEstimators", "LeafUpdate"]


class LeafUpdate(NamedTuple):
    """What one update did, per network: whether it was discarded (non-finite) and whether a leaf was projected
    back to stability; and how many leaves were updated."""

    rejected: tuple
    projected: tuple
    n_updated: int
    n_rejected: int = 0  # leaves with a non-finite result
    n_projected: int = 0  # leaves projected back


class LeafEstimators:
    """The RLS state of all stacked leaves.

    Attributes
    ----------
    theta_ : ndarray (m, q)
        Local model parameters, stacked layout (:meth:`NetworkStack.to_stacked
        <online_lmn.stack.NetworkStack.to_stacked>`), scaled coordinates. The compiled update changes it (and
        ``P_``) in place, the numpy one replaces it: copy it to keep a snapshot.
    P_ : ndarray (m, q, q)
        Their covariances, in the units of a parameter covariance (:mod:`online_lmn.rls`).
    seed_trace_ : ndarray (m,)
        trace(P_i) of the seed: the trace bound is a multiple of it.
    lambda_, innovation_, n_updates_ : ndarray (m,)
        Last forgetting factor applied, last error used, number of updates.
    """

    ARRAYS = ("theta_", "P_", "seed_trace_", "lambda_", "innovation_", "n_updates_")
    """The per-leaf state (what an online state file keeps)."""

    def __init__(self, stack, theta: np.ndarray, p: np.ndarray, noise_var: np.ndarray, rho_max: np.ndarray):
        self.stack = stack
        self.theta_ = theta
        self.P_ = p
        self.seed_trace_ = np.einsum("mii->m", p)
        self._bound = (None, None, None)
        self.noise_var = np.maximum(np.asarray(noise_var, dtype=float), MIN_NOISE_VAR)  # per network
        self.r = self.noise_var[stack.leaf_net]  # measurement-noise variance per leaf
        self.rho_max = np.asarray(rho_max, dtype=float)  # spectral-radius bound per leaf
        self.rho_max_list = self.rho_max.tolist()
        self.compiled = stack.compiled and stack.order <= kernels.MAX_ORDER  # online_lmn.kernels
        self._kernels = kernels.compiled() if self.compiled else None
        self._none = (False,) * stack.n_nets
        self._leaf_net = stack.leaf_net.tolist()
        m = stack.n_leaves
        # the compiled update's arguments from the caller's lists, kept (a handful of patterns, met tick after tick)
        self._masks = {}  # networks that learn (tuple of bool) -> their bool array
        self._networks = {}  # bits of networks (online_lmn.kernels.rls) -> per network, bool
        self._local = np.zeros(m, dtype=bool)  # every leaf's prediction its own output
        self._no_y_hat = np.zeros(stack.n_nets)
        self._status = np.zeros(m, dtype=np.int8)  # the compiled update's per-leaf outcome (online_lmn.kernels.rls)
        self.lambda_ = np.ones(m)
        self.innovation_ = np.full(m, np.nan)
        self.n_updates_ = np.zeros(m, dtype=np.int64)

    @classmethod
    def seeded(cls, identifier, stack, noise_var, ridge: float, rho_max) -> "LeafEstimators":
        """From the offline fit: theta_i as fitted, ``P_i = sigma^2 (R' D_i R + rho I)^-1`` (a vague prior
        ``1e3 sigma^2 I`` for a model saved without its information matrices)."""
        theta = np.zeros((stack.n_leaves, stack.q))
        p = np.zeros((stack.n_leaves, stack.q, stack.q))
        noise_var = np.maximum(np.asarray(noise_var, dtype=float), MIN_NOISE_VAR)
        for k, o in enumerate(stack.outputs):
            net = identifier.networks_[o]
            info = getattr(identifier, "leaf_information_", {}).get(o)
            seed = np.stack([seed_covariance(info[i], noise_var[k], ridge) if info is not None
                             else np.eye(net.n_features + 1) * noise_var[k] * 1e3 for i in range(net.n_leaves)])
            theta[stack.leaf_slices[k]] = stack.to_stacked(k, net.theta)
            p[stack.leaf_slices[k]] = stack.covariance_to_stacked(k, seed)
        return cls(stack, theta, p, noise_var, rho_max)

    def update(self, x: np.ndarray, measured, phi: np.ndarray, learn: list, threshold: float, forgetting: float,
               trace_factor: float, f: np.ndarray, y_hat: np.ndarray | None = None,
               blended: np.ndarray | None = None) -> LeafUpdate:
        """Update the active leaves, those with validity ``phi >= threshold`` in the networks that ``learn``, from
        regressors ``x`` (m, q), their network's ``measured`` output (per network, a list or an array) and the
        prediction the error is measured against: each leaf's own output ``f`` (the local error) or, for the leaves
        where ``blended`` (m,) is true, its network's output ``y_hat`` (the global one).

        Every leaf goes through :func:`~online_lmn.rls.rls_step` (a fixed handful of vector operations, whatever
        is active) with the inactive ones at weight 0, which leaves them exactly as they are: cheaper than
        gathering and scattering the active ones, and the same arithmetic for each leaf."""
        st = self.stack
        if self.compiled:
            return self._update_compiled(x, measured, phi, learn, threshold, forgetting, trace_factor, f, y_hat,
                                         blended)
        prediction = f if blended is None else np.where(blended, y_hat[st.leaf_net], f)
        active = phi >= threshold
        if not all(learn):
            active &= np.asarray(learn)[st.leaf_net]
        if not active.any():
            return LeafUpdate(self._none, self._none, 0)
        y = np.asarray(measured)[st.leaf_net]
        e = np.where(active, y - prediction, 0.0)  # inactive leaves: no error (their y may be missing)
        if not math.isfinite(e.sum()):  # never expected (an active leaf's output is measured): not learned from
            active = active & np.isfinite(e)
            e = np.where(active, e, 0.0)
        w = phi * active
        lam = 1.0 - (1.0 - forgetting) * w  # leaf_forgetting; 1 for inactive leaves
        theta, p, finite = rls_step(self.theta_, self.P_, x, e, w, lam, self.r, self.trace_bound(trace_factor))
        rejected = projected = self._none
        keep, n_bad, n_proj = active, 0, 0
        if finite is not None:  # one leaf with a non-finite result discards its network's whole update
            bad = active & ~finite
            nets = set(st.leaf_net[bad].tolist())
            rejected = tuple(k in nets for k in range(st.n_nets))
            n_bad = int(bad.sum())
            keep = active & ~np.asarray(rejected)[st.leaf_net]
            theta = np.where(keep[:, None], theta, self.theta_)
            p = np.where(keep[:, None, None], p, self.P_)
        if st.order:  # the updated leaves' AR parts: rarely unstable, then projected back
            a = st.ar_coefficients(theta)
            unstable = unstable_rows(a, self.rho_max_list, np.flatnonzero(keep).tolist())
            for leaf in unstable:
                cols, rest, present = st.ar_split[leaf]
                theta[leaf] = project_posterior(theta[leaf], p[leaf], cols, rest, present, st.ar_scale[leaf],
                                                a[leaf], self.rho_max_list[leaf])
            if unstable:
                nets = set(st.leaf_net[unstable].tolist())
                projected, n_proj = tuple(k in nets for k in range(st.n_nets)), len(unstable)
        self.theta_, self.P_ = theta, p
        np.copyto(self.lambda_, lam, where=keep)
        np.copyto(self.innovation_, e, where=keep)
        self.n_updates_ += keep
        return LeafUpdate(rejected, projected, int(np.count_nonzero(keep)), n_bad, n_proj)

    def _update_compiled(self, x, measured, phi, learn, threshold, forgetting, trace_factor, f, y_hat,
                         blended) -> LeafUpdate:
        """:meth:`update` in one compiled loop (:func:`online_lmn.kernels.rls`)."""
        st = self.stack
        key = tuple(learn)
        mask = self._masks.get(key)
        if mask is None:
            mask = self._masks[key] = np.array(key, dtype=bool)
        if blended is None:
            blended, y_hat = self._local, self._no_y_hat
        n_updated, n_rejected, n_projected, rejected, projected = self._kernels.rls(  # theta_, P_ updated in place
            self.theta_, self.P_, x, np.asarray(measured, dtype=float), f, y_hat, blended, phi, mask,
            float(threshold), float(forgetting), self.r, self.trace_bound(trace_factor), st.ar_inv_scale, st.ar_scale,
            st.used, st.n_used, self.rho_max, st.leaf_net, st.n_nets, self.lambda_, self.innovation_, self.n_updates_,
            self._status)
        if not (rejected or projected):  # the common case: nothing discarded or projected
            return LeafUpdate(self._none, self._none, n_updated)
        # (projections are common where leaves learn toward their margin, as vx's toward the integrator)
        return LeafUpdate(self._per_network(rejected), self._per_network(projected), n_updated, n_rejected,
                          n_projected)

    def _per_network(self, bits: int) -> tuple:
        """Networks given as bits (network k: bit k) as a bool per network."""
        out = self._networks.get(bits)
        if out is None:
            out = self._networks[bits] = tuple(bool(bits >> k & 1) for k in range(self.stack.n_nets))
        return out

    def inflate(self, networks: list, factor: float, trace_factor: float) -> None:
        """Covariance resetting: the leaves of the ``networks`` (per network, bool) get ``P_i`` multiplied by
        ``factor``, at most up to the trace bound (a leaf already there stays), in place."""
        bound = self.trace_bound(trace_factor)
        leaves = [i for i, k in enumerate(self._leaf_net) if networks[k]]
        trace = np.einsum("mii->m", self.P_[leaves])
        scale = np.clip(bound[leaves] / trace, 1.0, factor)
        self.P_[leaves] *= scale[:, None, None]

    def copy(self) -> "LeafEstimators":
        """An independent copy of the state (the same stack and bounds)."""
        out = LeafEstimators(self.stack, self.theta_.copy(), self.P_.copy(), self.noise_var, self.rho_max)
        for name in self.ARRAYS[2:]:
            setattr(out, name, getattr(self, name).copy())
        return out

    def take(self, other: "LeafEstimators", k: int) -> None:
        """Network k's leaves take ``other``'s state (parameters, covariances, and what the updates recorded)."""
        sl = self.stack.leaf_slices[k]
        for name in self.ARRAYS:
            getattr(self, name)[sl] = getattr(other, name)[sl]
        self.refresh()

    def refresh(self) -> None:
        """After the arrays were written in place: the trace bound follows the seed's trace again."""
        self._bound = (None, None, None)

    def trace_bound(self, trace_factor: float) -> np.ndarray:
        """The trace bound of every leaf's P: ``trace_factor`` times its seed's trace (kept between ticks)."""
        if self._bound[0] != trace_factor or self._bound[1] is not self.seed_trace_:
            self._bound = (trace_factor, self.seed_trace_, trace_factor * self.seed_trace_)
        return self._bound[2]

    def parameters(self, k: int) -> np.ndarray:
        """Network k's current parameters (M, p + 1), scaled coordinates, natural order."""
        return self.stack.from_stacked(k, self.theta_[self.stack.leaf_slices[k]])

    def covariances(self, k: int) -> np.ndarray:
        """Network k's current covariances (M, p + 1, p + 1), natural order."""
        return self.stack.covariance_from_stacked(k, self.P_[self.stack.leaf_slices[k]])

    def diagnostics(self, k: int, trace_factor: float, validity: np.ndarray) -> list[dict]:
        """Per leaf of network k: effective memory 1 / (1 - lambda_i) in ticks, trace(P_i) and its bound,
        lambda_i, last innovation, update count, last validity."""
        tr = np.einsum("mii->m", self.P_)
        sl = self.stack.leaf_slices[k]
        return [{"effective_memory": math.inf if self.lambda_[i] >= 1.0 else 1.0 / (1.0 - float(self.lambda_[i])),
                 "trace_P": float(tr[i]), "trace_bound": float(self.trace_bound(trace_factor)[i]),
                 "lambda": float(self.lambda_[i]), "last_innovation": float(self.innovation_[i]),
                 "updates": int(self.n_updates_[i]), "validity": float(validity[i])}
                for i in range(sl.start, sl.stop)]
