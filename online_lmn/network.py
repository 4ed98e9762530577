"""The local model network: local linear models blended by a binary tree of sigmoid validity functions.

Notation follows the seed paper:

- output, eq. 1: ``y_hat(u) = sum_i Phi_i(u) f_i(u)``, i = 1..M leaves;
- local linear model, eq. 2: ``f_i(u) = theta_i0 + theta_i1 z_1 + ... + theta_ip z_p``;
- splitting function of inner node j, eq. 13: ``psi_j(u) = 1 / (1 + exp(-s_j (z_a(j) - c_j)))``, an
  axis-orthogonal sigmoid (the direction vector d_j has one non-zero entry, on axis a(j)) that is the validity of
  the node's *upper* child; ``1 - psi_j`` is that of the *lower* child;
- leaf validity, eqs. 7-11: the product of the splitting functions on the path from the root, so the leaves form a
  partition of unity by construction (eq. 12): no normalisation, no reactivation.

Inputs are scaled internally, ``z = (u - offset) / scale`` (min-max over the training data, so the root region is
the unit cube); the network takes and returns raw (physical) values. Leaf parameters ``theta`` live in the scaled
coordinates, which keeps every local least-squares problem well conditioned; :meth:`LocalModelNetwork.leaf_parameters`
converts them to physical units.

This module is pure numpy: no I/O. Serialisation is to and from plain dicts (``to_dict`` / ``from_dict``); files
are the business of :mod:`online_lmn.persistence`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .exceptions import ModelFileError

__all__ = ["LocalModelNetwork", "Split", "sigmoid"]

FORMAT = "online_lmn.LocalModelNetwork"
VERSION = 1


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function, overflow-free: ``1 / (1 + exp(-x)) = (1 + tanh(x / 2)) / 2``."""
    return 0.5 * (1.0 + np.tanh(0.5 * x))


@dataclass
class Split:
    """An inner node: sigmoid split of its region along one axis (eq. 13)."""

    feature: int  # axis a(j)
    center: float  # c_j in scaled coordinates (d_j0 = -s_j c_j)
    steepness: float  # s_j, 1 / scaled length
    lower: int  # child on the side z < c: node id; leaves are encoded as ~leaf_index (negative)
    upper: int  # child on the side z > c


@dataclass
class LocalModelNetwork:
    """A fitted local model network (see the module docstring for the equations).

    Parameters
    ----------
    offset, scale : ndarray, shape (p,)
        Input scaling ``z = (u - offset) / scale``.
    theta : ndarray, shape (M, p + 1)
        Local model parameters in scaled coordinates, intercept first (eq. 2).
    lower, upper : ndarray, shape (M, p)
        Each leaf's hyper-rectangle in scaled coordinates.
    splits : list of Split
        Inner nodes; ``splits[0]`` is the root (empty for a single global linear model).
    feature_names : list of str, optional
    """

    offset: np.ndarray
    scale: np.ndarray
    theta: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    splits: list[Split] = field(default_factory=list)
    feature_names: list[str] | None = None

    def __post_init__(self) -> None:
        self.offset = np.asarray(self.offset, dtype=float)
        self.scale = np.asarray(self.scale, dtype=float)
        self.theta = np.atleast_2d(np.asarray(self.theta, dtype=float))
        self.lower = np.atleast_2d(np.asarray(self.lower, dtype=float))
        self.upper = np.atleast_2d(np.asarray(self.upper, dtype=float))
        self.compile()

    # ------------------------------------------------------------------ structure
    @property
    def n_features(self) -> int:
        return self.offset.shape[0]

    @property
    def n_leaves(self) -> int:
        return self.theta.shape[0]

    def compile(self) -> None:
        """Precompute the arrays of the vectorised forward pass; call after changing the tree."""
        p, m, j = self.n_features, self.n_leaves, len(self.splits)
        if self.theta.shape != (m, p + 1) or self.lower.shape != (m, p) or self.upper.shape != (m, p):
            raise ValueError(f"inconsistent shapes: theta {self.theta.shape}, lower {self.lower.shape}, "
                             f"upper {self.upper.shape} for {p} features")
        self._feat = np.array([s.feature for s in self.splits], dtype=np.intp)
        self._center = np.array([s.center for s in self.splits], dtype=float)
        self._steep = np.array([s.steepness for s in self.splits], dtype=float)
        # paths: for leaf i, indices into the columns [psi_0..psi_J-1, 1-psi_0..1-psi_J-1, 1]
        paths: list[list[int]] = [[] for _ in range(m)]
        seen = np.zeros(m, dtype=bool)

        def walk(node: int, path: list[int]) -> None:
            if node < 0:
                leaf = ~node
                if not 0 <= leaf < m or seen[leaf]:
                    raise ValueError(f"tree refers to leaf {leaf} twice or out of range")
                seen[leaf] = True
                paths[leaf] = path
                return
            if node >= j:
                raise ValueError(f"tree refers to missing split {node}")
            s = self.splits[node]
            walk(s.lower, path + [j + node])
            walk(s.upper, path + [node])

        walk(0 if j else ~0, [])
        if not seen.all():
            raise ValueError(f"leaves {np.flatnonzero(~seen).tolist()} are not reachable from the root")
        depth = max((len(pth) for pth in paths), default=0)
        self._paths = np.full((m, max(depth, 1)), 2 * j, dtype=np.intp)
        for i, pth in enumerate(paths):
            self._paths[i, :len(pth)] = pth
        self._depth = depth

    # ------------------------------------------------------------------ forward pass
    def transform(self, u: np.ndarray) -> np.ndarray:
        """Scaled inputs ``z = (u - offset) / scale``."""
        return (np.asarray(u, dtype=float) - self.offset) / self.scale

    def validity_scaled(self, z: np.ndarray) -> np.ndarray:
        """Validities (n, M) of scaled inputs ``z`` (n, p).

        Walks the tree from the root, multiplying each node's validity by psi_j or 1 - psi_j (eqs. 7-11, 13):
        memory O(n (M + depth)), where gathering every path's factors at once would need O(n M depth).
        """
        n = z.shape[0]
        if not self.splits:
            return np.ones((n, 1))
        phi = np.empty((n, self.n_leaves))
        stack = [(0, None)]  # (node, its validity; None for the root's 1)
        while stack:
            node, v = stack.pop()
            if node < 0:
                phi[:, ~node] = 1.0 if v is None else v
                continue
            s = self.splits[node]
            psi = sigmoid(s.steepness * (z[:, s.feature] - s.center))  # eq. 13
            stack.append((s.lower, 1.0 - psi if v is None else v * (1.0 - psi)))
            stack.append((s.upper, psi if v is None else v * psi))
        return phi

    def validity(self, u: np.ndarray) -> np.ndarray:
        """Validity functions Phi_i(u) of every leaf, shape (n, M); rows sum to one (eq. 12)."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        return self.validity_scaled(self.transform(u))

    def local_outputs(self, u: np.ndarray) -> np.ndarray:
        """Every local model's output f_i(u) (eq. 2), shape (n, M)."""
        z = self.transform(np.atleast_2d(u))
        return self.theta[:, 0] + z @ self.theta[:, 1:].T

    def predict(self, u: np.ndarray) -> np.ndarray:
        """Network output for a batch (eq. 1), shape (n,)."""
        z = self.transform(np.atleast_2d(u))
        phi = self.validity_scaled(z)
        f = self.theta[:, 0] + z @ self.theta[:, 1:].T
        return np.einsum("ij,ij->i", phi, f)

    def predict_one(self, u: np.ndarray) -> float:
        """Network output for one sample (eq. 1) without batch overhead."""
        z = (np.asarray(u, dtype=float) - self.offset) / self.scale
        phi = self.validity_one_scaled(z)
        return float(phi @ (self.theta[:, 0] + self.theta[:, 1:] @ z))

    def validity_one_scaled(self, z: np.ndarray) -> np.ndarray:
        """Validities (M,) of one scaled sample ``z`` (p,)."""
        if not self.splits:
            return np.ones(1)
        psi = sigmoid(self._steep * (z[self._feat] - self._center))
        cols = np.concatenate([psi, 1.0 - psi, [1.0]])
        return cols[self._paths].prod(axis=1)

    # ------------------------------------------------------------------ introspection
    def leaf_parameters(self, physical: bool = True) -> np.ndarray:
        """Local model parameters, shape (M, p + 1), intercept first.

        With ``physical=True`` they act on raw inputs: ``f_i(u) = w_i0 + sum_k w_ik u_k``.
        """
        if not physical:
            return self.theta.copy()
        w = self.theta[:, 1:] / self.scale
        w0 = self.theta[:, 0] - w @ self.offset
        return np.column_stack([w0, w])

    def leaf_regions(self, physical: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Each leaf's hyper-rectangle ``(lower, upper)``, shape (M, p) each."""
        if not physical:
            return self.lower.copy(), self.upper.copy()
        return self.offset + self.lower * self.scale, self.offset + self.upper * self.scale

    def describe_splits(self) -> list[dict]:
        """The inner nodes in physical units: axis, its name, split position and transition width."""
        out = []
        for s in self.splits:
            name = self.feature_names[s.feature] if self.feature_names else f"u{s.feature}"
            out.append({"feature": s.feature, "name": name,
                        "position": float(self.offset[s.feature] + s.center * self.scale[s.feature]),
                        "width": float(self.scale[s.feature] / s.steepness),
                        "lower": s.lower, "upper": s.upper})
        return out

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """Plain-data form for versioned JSON; floats survive ``json`` exactly (repr round trip)."""
        return {
            "format": FORMAT, "version": VERSION,
            "n_features": self.n_features,
            "feature_names": list(self.feature_names) if self.feature_names is not None else None,
            "offset": self.offset.tolist(), "scale": self.scale.tolist(),
            "theta": self.theta.tolist(), "lower": self.lower.tolist(), "upper": self.upper.tolist(),
            "splits": [[s.feature, s.center, s.steepness, s.lower, s.upper] for s in self.splits],
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> "LocalModelNetwork":
        """Inverse of :meth:`to_dict`; raises :class:`ModelFileError` naming ``source`` on any problem."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            what = d.get("format") if isinstance(d, dict) else type(d).__name__
            raise ModelFileError(f"{source}: not a local model network (format {what!r})")
        if d.get("version") != VERSION:
            raise ModelFileError(f"{source}: local model network version {d.get('version')!r} is not supported "
                                 f"(this online_lmn reads version {VERSION})")
        try:
            p = int(d["n_features"])
            arrays = {k: np.asarray(d[k], dtype=float) for k in ("offset", "scale", "theta", "lower", "upper")}
            m = arrays["theta"].shape[0] if arrays["theta"].ndim == 2 else 1
            arrays["theta"] = arrays["theta"].reshape(m, p + 1)
            arrays["lower"] = arrays["lower"].reshape(m, p)
            arrays["upper"] = arrays["upper"].reshape(m, p)
            splits = [Split(int(f), float(c), float(s), int(lo), int(up)) for f, c, s, lo, up in d["splits"]]
            net = cls(offset=arrays["offset"].reshape(p), scale=arrays["scale"].reshape(p), theta=arrays["theta"],
                      lower=arrays["lower"], upper=arrays["upper"], splits=splits,
                      feature_names=d.get("feature_names"))
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{source}: corrupt local model network: {err}") from err
        bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
        if bad or not np.all(net.scale > 0):
            raise ModelFileError(f"{source}: corrupt local model network: non-finite or invalid {bad or ['scale']}")
        return net

    def copy(self) -> "LocalModelNetwork":
        return LocalModelNetwork.from_dict(self.to_dict())

    def save(self, path) -> None:
        """Versioned JSON, written atomically (see :mod:`online_lmn.persistence`)."""
        from .persistence import dump_json_atomic
        dump_json_atomic(self.to_dict(), path)

    @classmethod
    def load(cls, path) -> "LocalModelNetwork":
        """Read a file written by :meth:`save`; errors name the file and the problem."""
        from .persistence import load_json
        return cls.from_dict(load_json(path, FORMAT, (VERSION,)), source=str(path))
