"""Several networks as one batch: the forward pass of the online learner, a fixed number of numpy calls per tick.

The networks' regressors are concatenated into one vector ``z_all`` (each scaled by its own network's scaling),
their trees stacked (:func:`online_lmn.network.stack_trees`) and their leaves' parameters padded to the widest
regressor vector, so eqs. 1, 2 and 7-13 of all three networks are one call each. Built from the networks' public
parts only (scaling, ``tree``, ``theta``); nothing here does I/O.
"""

from __future__ import annotations

import numpy as np

from .narx import LagBuffer
from .network import stack_trees, validities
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
        Padded parameter count (widest network's p + 1).
    ar_columns, ar_scale : ndarray (m, L)
        Columns of each leaf's own-lag coefficients in the padded parameter vector (-1: none) and the scales that
        make them physical (:mod:`online_lmn.stability`).
    """

    def __init__(self, networks: dict, specs: dict, buffer):
        self.outputs = list(networks)
        nets = [networks[o] for o in self.outputs]
        self.q = max(n.n_features for n in nets) + 1
        gathered = [buffer.gather(specs[o]) for o in self.outputs]
        k = max(g[0].shape[1] for g in gathered)
        pad = buffer.values.size  # the constant 1 appended after the buffer
        self.positions = np.vstack([np.pad(g[0], ((0, 0), (0, k - g[0].shape[1])), constant_values=pad)
                                    for g in gathered])
        self.powers = np.vstack([np.pad(g[1], ((0, 0), (0, k - g[1].shape[1]))) for g in gathered])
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
        self.leaf_net = np.concatenate([np.full(n.n_leaves, k) for k, n in enumerate(nets)]).astype(np.intp)
        starts = np.cumsum([0] + [n.n_leaves for n in nets])
        self.leaf_slices = [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]
        zero = int(bases[-1] + nets[-1].n_features) + 1  # index of the trailing 0 in [1, z_all, 0]
        rows = []
        for k, n in enumerate(nets):
            row = [0] + [1 + int(bases[k]) + j for j in range(n.n_features)] + [zero] * (self.q - 1 - n.n_features)
            rows += [row] * n.n_leaves
        self.leaf_x = np.array(rows, dtype=np.intp)
        self._xfull = np.zeros(zero + 1)
        self._xfull[0] = 1.0
        parts = [ARPart.from_spec(specs[o]) for o in self.outputs]
        order = max((p.order for p in parts), default=0)
        self.ar_columns = np.full((len(self.leaf_net), order), -1, dtype=np.intp)
        self.ar_scale = np.ones((len(self.leaf_net), order))
        for k, (part, n) in enumerate(zip(parts, nets)):
            for i, j in enumerate(part.columns):
                if j >= 0:
                    self.ar_columns[self.leaf_slices[k], i] = 1 + j
                    self.ar_scale[self.leaf_slices[k], i] = n.scale[j]
        self.n_nets = len(nets)
        self.n_leaves = len(self.leaf_net)

    def scaled(self, flat_values: np.ndarray, flat_measured: np.ndarray):
        """Every network's scaled regressors ``z_all`` from the flattened lag buffer (:meth:`LagBuffer.terms
        <online_lmn.narx.LagBuffer.terms>`), and per factor whether it is a stand-in (not a measurement)."""
        u, _ = LagBuffer.terms(flat_values, flat_measured, self.positions, self.powers)
        stand_in = ~np.append(flat_measured, True)[self.positions]
        return (u - self.offset) / self.scale, stand_in

    def forward(self, z: np.ndarray, theta: np.ndarray):
        """Validities (eqs. 7-11, 13), regressors ``x = [1, z]`` and local outputs (eq. 2) of every leaf, and every
        network's output (eq. 1): ``phi (m,), x (m, q), f (m,), y_hat (n_nets,)``."""
        xfull = self._xfull.copy()
        xfull[1:-1] = z
        x = xfull[self.leaf_x]
        phi = validities(z, self.tree)
        f = np.einsum("mq,mq->m", x, theta)
        y_hat = np.bincount(self.leaf_net, weights=phi * f, minlength=self.n_nets)
        return phi, x, f, y_hat

    def ar_coefficients(self, theta_rows: np.ndarray, leaves: np.ndarray) -> np.ndarray:
        """Physical own-lag coefficients (len(leaves), L) of the parameter rows ``theta_rows`` of stacked leaves
        ``leaves``."""
        cols = self.ar_columns[leaves]
        a = np.take_along_axis(theta_rows, np.maximum(cols, 0), axis=1) / self.ar_scale[leaves]
        return np.where(cols >= 0, a, 0.0)
