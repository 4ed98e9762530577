"""Several networks as one batch: the forward pass of the online learner, a fixed number of numpy calls per tick.

The networks' regressors are concatenated into one vector ``z_all`` (each scaled by its own network's scaling),
their trees stacked (:func:`online_lmn.network.stack_trees`) and their leaves' parameters padded to the widest
regressor vector, so eqs. 1, 2 and 7-13 of all three networks are one call each. Built from the networks' public
parts only (scaling, ``tree``, ``theta``); nothing here does I/O.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .envelope import outside_range
from .narx import factor
from .network import stack_trees, validities
from .regressors import V_MIN
from .stability import ARPart

__all__ = ["NetworkStack"]


class NetworkStack:
    """The networks of ``outputs`` stacked for one-sample evaluation.

    Parameters
    ----------
    networks, specs : mappings output -> LocalModelNetwork, RegressorSpec
    buffer : LagBuffer
        Where the regressors come from (its flat positions are gathered).

    Attributes
    ----------
    leaf_net : ndarray (m,)
        Network index of each stacked leaf; ``leaf_slices[k]`` the leaves of network k.
    q : int
        Stacked parameter count. Every leaf's parameters sit in one layout, ``[intercept, y(k-1) .. y(k-L), the
        other regressors, padding]`` (:meth:`to_stacked` / :meth:`from_stacked` convert), so every leaf's
        autoregressive coefficients are the columns ``1 .. L``: the stability check after an update is a slice.
    ar_scale : ndarray (m, L)
        The scales that make those coefficients physical (:mod:`online_lmn.stability`); absent lags have a
        zero column (their regressor is the constant 0).
    """

    def __init__(self, networks: dict, specs: dict, buffer):
        self.outputs = list(networks)
        nets = [networks[o] for o in self.outputs]
        gathered = [buffer.gather(specs[o]) for o in self.outputs]
        k = max(g[0].shape[1] for g in gathered)
        pad = buffer.values.size  # the constant 1 appended after the buffer
        self.positions = np.vstack([np.pad(g[0], ((0, 0), (0, k - g[0].shape[1])), constant_values=pad)
                                    for g in gathered])
        self.powers = np.vstack([np.pad(g[1], ((0, 0), (0, k - g[1].shape[1]))) for g in gathered])
        self.absolute = np.array([t.absolute for o in self.outputs for t in specs[o].terms], dtype=bool)
        outputs_at = np.append(np.isin(np.arange(buffer.values.size) % len(buffer.signals),
                                       [buffer.signals.index(o) for o in self.outputs]), False)
        self.factor_is_output = outputs_at[self.positions] & (self.powers != 0)
        self.offset = np.concatenate([n.offset for n in nets])
        self.scale = np.concatenate([n.scale for n in nets])
        self.term_net = np.concatenate([np.full(n.n_features, k) for k, n in enumerate(nets)]).astype(np.intp)
        self.term_is_output = self.factor_is_output.any(axis=1)  # a term made (in part) of modelled outputs
        self.term_onehot = (np.arange(len(nets))[:, None] == self.term_net[None, :]).astype(float)
        bases = np.cumsum([0] + [n.n_features for n in nets])[:-1]
        self.tree = stack_trees([n.tree for n in nets], list(bases))
        self.trees = [(int(b), n.tree) for b, n in zip(bases, nets)]  # each network's own tree, where its z starts
        self.leaf_net = np.concatenate([np.full(n.n_leaves, k) for k, n in enumerate(nets)]).astype(np.intp)
        starts = np.cumsum([0] + [n.n_leaves for n in nets])
        self.leaf_slices = [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]
        self.n_nets = len(nets)
        self.n_leaves = len(self.leaf_net)
        # the layout: slots[k][s] is the natural parameter index (0 intercept, 1 + j term j) in slot s, -1 empty
        parts = [ARPart.from_spec(specs[o]) for o in self.outputs]
        self.order = max((p.order for p in parts), default=0)
        layouts = []
        for part, n in zip(parts, nets):
            ar = [1 + j if j >= 0 else -1 for j in part.columns] + [-1] * (self.order - part.order)
            rest = [1 + j for j in range(n.n_features) if j not in set(part.columns)]
            layouts.append([0] + ar + rest)
        self.q = max(len(lay) for lay in layouts)
        self.slots = [np.array(lay + [-1] * (self.q - len(lay)), dtype=np.intp) for lay in layouts]
        zero = int(bases[-1] + nets[-1].n_features) + 1  # index of the trailing 0 in [1, z_all, 0]
        rows = []
        for k, n in enumerate(nets):
            row = [0 if s == 0 else 1 + int(bases[k]) + s - 1 if s > 0 else zero for s in self.slots[k]]
            rows += [row] * n.n_leaves
        self.leaf_x = np.array(rows, dtype=np.intp)
        self._xfull = np.zeros(zero + 1)
        self._xfull[0] = 1.0
        self.ar_scale = np.ones((self.n_leaves, self.order))
        self.ar_inv_scale = np.zeros((self.n_leaves, self.order))
        self.ar_split = []  # per network: AR slots present, the other used slots, which lags are present
        for k, n in enumerate(nets):
            ar_slots = self.slots[k][1:1 + self.order]
            present = ar_slots > 0
            self.ar_scale[self.leaf_slices[k]][:, present] = n.scale[ar_slots[present] - 1]
            self.ar_inv_scale[self.leaf_slices[k], :] = np.where(present, 1.0 / self.ar_scale[self.leaf_slices[k]],
                                                                  0.0)
            cols = np.flatnonzero(present) + 1
            rest = np.array([s for s in range(self.q) if s not in set(cols.tolist()) and self.slots[k][s] >= 0])
            self.ar_split.append((cols, rest, present))
        self.ar_split = [self.ar_split[k] for k in self.leaf_net]  # per leaf

        # the common case of the gather: first factors for every term, then the few product / quotient terms
        self._first = self.positions[:, 0]
        extra = np.flatnonzero((self.powers[:, 1:] != 0).any(axis=1)) if self.positions.shape[1] > 1 else []
        self._products = [(int(i), [(int(q), int(pw)) for q, pw in zip(self.positions[i, 1:], self.powers[i, 1:])
                                    if pw != 0]) for i in extra]
        self._absolute = np.flatnonzero(self.absolute)
        # the same as flat arrays for the compiled kernels (online_lmn.kernels), when they are enabled; ``used``:
        # per leaf, which slots of the layout hold a parameter
        self.compiled = kernels.enabled()
        if self.compiled:
            self.used = np.array([self.slots[k] >= 0 for k in self.leaf_net], dtype=bool)
            # per leaf, one past its last used slot: where the compiled update's arithmetic ends
            self.n_used = np.array([np.flatnonzero(u)[-1] + 1 if u.any() else 0 for u in self.used], dtype=np.intp)
            flat = [(i, q, pw < 0) for i, factors in self._products for q, pw in factors]
            self._kernel_regressors = (self._first.astype(np.intp), np.array([f[0] for f in flat], dtype=np.intp),
                                       np.array([f[1] for f in flat], dtype=np.intp),
                                       np.array([f[2] for f in flat], dtype=bool), self._absolute.astype(np.intp),
                                       self.offset, self.scale, float(V_MIN), self.term_net)
            t = self.tree
            self._kernel_tree = (t.feature.astype(np.intp), t.center, t.steepness, t.paths.astype(np.intp))
            self._kernels = kernels.compiled()
            # the compiled calls write into these (the arrays a tick holds; allocating them per call costs more
            # than the arithmetic at these sizes)
            self._z = np.empty(self._first.size)
            self._out = (np.empty(self.n_leaves), np.empty((self.n_leaves, self.q)), np.empty(self.n_leaves),
                         np.empty(self.n_nets))

    def to_stacked(self, k: int, theta: np.ndarray) -> np.ndarray:
        """Network k's parameters (M, p + 1), natural order, in the stacked layout (M, q)."""
        out = np.zeros((theta.shape[0], self.q))
        used = self.slots[k] >= 0
        out[:, used] = theta[:, self.slots[k][used]]
        return out

    def from_stacked(self, k: int, theta: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_stacked`."""
        used = self.slots[k] >= 0
        out = np.zeros((theta.shape[0], int(used.sum())))
        out[:, self.slots[k][used]] = theta[:, used]
        return out

    def covariance_to_stacked(self, k: int, p: np.ndarray) -> np.ndarray:
        """Network k's leaf covariances (M, p + 1, p + 1) in the stacked layout (M, q, q)."""
        used = np.flatnonzero(self.slots[k] >= 0)
        nat = self.slots[k][used]
        out = np.zeros((p.shape[0], self.q, self.q))
        out[:, used[:, None], used[None, :]] = p[:, nat[:, None], nat[None, :]]
        return out

    def covariance_from_stacked(self, k: int, p: np.ndarray) -> np.ndarray:
        used = np.flatnonzero(self.slots[k] >= 0)
        nat = self.slots[k][used]
        out = np.zeros((p.shape[0], used.size, used.size))
        out[:, nat[:, None], nat[None, :]] = p[:, used[:, None], used[None, :]]
        return out

    def regressors(self, flat_values: np.ndarray, margin: float) -> tuple[np.ndarray, int]:
        """Every network's scaled regressors ``z_all`` from the flattened lag buffer (each term's factors
        multiplied, a quotient's divisor floored at ``V_MIN``, absolute values where asked, scaled by the
        network's offset and scale), and the networks with a regressor outside the training range widened by
        ``margin`` (``z < -margin`` or ``z > 1 + margin``) as bits, ``1 << k`` for network k (0: none).
        Compiled, ``z_all`` is the stack's own array, overwritten by the next call."""
        if self.compiled:
            return self._z, self._kernels.regressors(flat_values, *self._kernel_regressors, self._z, float(margin))
        u = flat_values[self._first]
        for i, factors in self._products:
            for q, pw in factors:
                u[i] *= factor(float(flat_values[q]), pw)
        if self._absolute.size:
            u[self._absolute] = np.abs(u[self._absolute])
        z = (u - self.offset) / self.scale
        outside = outside_range(z, margin)
        return z, sum(1 << int(k) for k in np.unique(self.term_net[outside])) if outside.any() else 0

    def outside(self, bits: int) -> tuple:
        """Per network, whether it is among ``bits`` (:meth:`regressors`' networks outside the range)."""
        return tuple(bool(bits >> k & 1) for k in range(self.n_nets))

    def stand_ins(self, flat_measured: np.ndarray) -> tuple[tuple, tuple]:
        """Per network, from which entries of the flattened lag buffer are measurements: whether one of its terms
        has an input factor that is not (a substituted input: ``held``), and whether one has an output factor that
        is not (``virtual``)."""
        stand_in = ~np.append(flat_measured, True)[self.positions]
        held = (stand_in & ~self.factor_is_output & (self.powers != 0)).any(axis=1)
        virtual = (stand_in & self.factor_is_output).any(axis=1)
        per_net = np.stack((held, virtual)).astype(float) @ self.term_onehot.T > 0
        return tuple(per_net[0].tolist()), tuple(per_net[1].tolist())

    def forward(self, z: np.ndarray, theta: np.ndarray):
        """Validities (eqs. 7-11, 13), regressors ``x = [1, z]`` and local outputs (eq. 2) of every leaf, and every
        network's output (eq. 1): ``phi (m,), x (m, q), f (m,), y_hat (n_nets,)``. Compiled, they are the stack's
        own arrays, overwritten by the next call."""
        if self.compiled:
            self._kernels.forward(z, *self._kernel_tree, self.leaf_x, theta, self.leaf_net, *self._out)
            return self._out
        xfull = self._xfull.copy()
        xfull[1:-1] = z
        x = xfull[self.leaf_x]
        phi = validities(z, self.tree)
        f = (x * theta).sum(axis=1)
        y_hat = np.bincount(self.leaf_net, weights=phi * f, minlength=self.n_nets)
        return phi, x, f, y_hat

    def outputs_of(self, k: int, z_rows: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Network k's output (eq. 1) at each row of ``z_rows`` (n, all networks' scaled regressors, as
        :meth:`regressors` gives them). Unlike :meth:`forward`, it leaves the stack's own arrays as they are: compiled,
        it runs network k's leaves alone (:func:`online_lmn.kernels.network_outputs`); with numpy alone, it
        evaluates network k's own tree."""
        if self.compiled:  # network k's leaves alone, every row in one call
            y = np.empty(len(z_rows))
            self._kernels.network_outputs(np.ascontiguousarray(z_rows), *self._kernel_tree, self.leaf_x, theta,
                                          self.leaf_net, k, y)
            return y
        leaves, (first, tree) = self.leaf_slices[k], self.trees[k]
        xfull = np.zeros((len(z_rows), self._xfull.size))
        xfull[:, 0] = 1.0
        xfull[:, 1:-1] = z_rows
        phi = validities(z_rows[:, first:], tree)  # its own tree on its own regressors, which start at ``first``
        return (phi * (xfull[:, self.leaf_x[leaves]] * theta[leaves]).sum(axis=2)).sum(axis=1)

    def ar_coefficients(self, theta: np.ndarray, leaves: np.ndarray | None = None) -> np.ndarray:
        """Physical own-lag coefficients (M, L) of stacked parameters ``theta`` (M, q) of every leaf or, with
        ``leaves``, of the rows ``theta`` holds for those leaves (0 for an absent lag)."""
        inv = self.ar_inv_scale if leaves is None else self.ar_inv_scale[leaves]
        return theta[:, 1:1 + self.order] * inv
