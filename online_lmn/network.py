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

__all__ = ["LocalModelNetwork", "Split", "Tree", "sigmoid", "splitting_function", "validities",
           "validity_gradient", "stack_trees", "split_columns"]

FORMAT = "online_lmn.LocalModelNetwork"
VERSION = 1

# rows per block in the batch validity product: keeps the gathered (rows, M, depth) block near 2 MiB
_BLOCK_ELEMENTS = 1 << 18
_ONE = np.ones(1)


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function, overflow-free: ``1 / (1 + exp(-x)) = (1 + tanh(x / 2)) / 2``."""
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def splitting_function(z_axis: np.ndarray, center, steepness) -> np.ndarray:
    """Eq. 13 for an axis-orthogonal split: ``psi = 1 / (1 + exp(-s (z_a - c)))``, the upper child's factor."""
    return sigmoid(steepness * (z_axis - center))


@dataclass
class Split:
    """An inner node: sigmoid split of its region along one axis (eq. 13)."""

    feature: int  # axis a(j)
    center: float  # c_j in scaled coordinates (d_j0 = -s_j c_j)
    steepness: float  # s_j, 1 / scaled length
    lower: int  # child on the side z < c: node id; leaves are encoded as ~leaf_index (negative)
    upper: int  # child on the side z > c


@dataclass(frozen=True)
class Tree:
    """A tree of splits as flat arrays: what the validity kernel needs, public so that callers may stack trees.

    ``paths[i]`` lists, for leaf i, the columns of ``[psi_0 .. psi_J-1, 1 - psi_0 .. 1 - psi_J-1, 1]`` whose
    product is the leaf's validity (eqs. 7-11); rows shorter than the deepest leaf are padded with the constant 1.
    """

    feature: np.ndarray  # (J,) axis of each split
    center: np.ndarray  # (J,)
    steepness: np.ndarray  # (J,)
    paths: np.ndarray  # (M, depth) column indices

    @property
    def n_splits(self) -> int:
        return int(self.feature.shape[0])

    @property
    def n_leaves(self) -> int:
        return int(self.paths.shape[0])

    @classmethod
    def from_splits(cls, splits: list[Split], n_leaves: int) -> "Tree":
        """Walk the tree from the root and record every leaf's path; errors name what is inconsistent."""
        j = len(splits)
        paths: list[list[int] | None] = [None] * n_leaves

        def walk(node: int, path: list[int]) -> None:
            if node < 0:
                leaf = ~node
                if not 0 <= leaf < n_leaves or paths[leaf] is not None:
                    raise ValueError(f"tree refers to leaf {leaf} twice or out of range")
                paths[leaf] = path
                return
            if node >= j:
                raise ValueError(f"tree refers to missing split {node}")
            s = splits[node]
            walk(s.lower, path + [j + node])
            walk(s.upper, path + [node])

        walk(0 if j else ~0, [])
        missing = [i for i, pth in enumerate(paths) if pth is None]
        if missing:
            raise ValueError(f"leaves {missing} are not reachable from the root")
        depth = max(1, max(len(pth) for pth in paths))
        arr = np.full((n_leaves, depth), 2 * j, dtype=np.intp)
        for i, pth in enumerate(paths):
            arr[i, :len(pth)] = pth
        return cls(np.array([s.feature for s in splits], dtype=np.intp),
                   np.array([s.center for s in splits], dtype=float),
                   np.array([s.steepness for s in splits], dtype=float), arr)


def split_columns(tree: Tree, z: np.ndarray) -> np.ndarray:
    """``[psi, 1 - psi, 1]`` of every split (eq. 13) for one sample (p,) or a batch (n, p): the columns
    ``Tree.paths`` index."""
    psi = splitting_function(z[..., tree.feature], tree.center, tree.steepness)
    return np.concatenate((psi, 1.0 - psi, np.ones(psi.shape[:-1] + (1,))), axis=-1)


def validities(z: np.ndarray, tree: Tree) -> np.ndarray:
    """Validity of every leaf (eqs. 7-11, 13): the product of the splitting functions on its path.

    The one implementation of the validity functions; every caller (the network's batch and single-sample
    paths, the online learner's stack of networks, the free run) uses it.

    Parameters
    ----------
    z : ndarray, shape (p,) or (n, p)
        Scaled inputs.
    tree : Tree

    Returns
    -------
    ndarray, shape (M,) or (n, M)
        Rows sum to one (eq. 12). Batches are processed in blocks of rows, so memory is O(n (M + J)) plus one
        block, not O(n M depth).
    """
    if tree.n_splits == 0:
        return np.ones(z.shape[:-1] + (tree.n_leaves,))
    if z.ndim == 1:  # one sample (the 10 Hz tick): the same arithmetic as split_columns, with fewer calls
        psi = 0.5 * (1.0 + np.tanh(0.5 * (tree.steepness * (z[tree.feature] - tree.center))))
        return np.concatenate((psi, 1.0 - psi, _ONE))[tree.paths].prod(axis=1)
    cols = split_columns(tree, z)
    n = cols.shape[0]
    rows = max(1, _BLOCK_ELEMENTS // tree.paths.size)
    if n <= rows:
        return cols[:, tree.paths].prod(axis=2)
    out = np.empty((n, tree.n_leaves))
    for s in range(0, n, rows):
        out[s:s + rows] = cols[s:s + rows][:, tree.paths].prod(axis=2)
    return out


def validity_gradient(z: np.ndarray, tree: Tree, axis: int, phi: np.ndarray | None = None) -> np.ndarray:
    """``d Phi_i / d z_axis`` of one sample (p,), shape (M,), or of a batch (n, p), shape (n, M).

    From eqs. 7-11 and 13: ``d ln psi / dz = s (1 - psi)`` and ``d ln (1 - psi) / dz = -s psi``, summed over the
    splits on the leaf's path that divide ``axis``, times Phi_i. Used by output-error training when an output's
    own lag schedules its network.
    """
    if phi is None:
        phi = validities(z, tree)
    if tree.n_splits == 0:
        return np.zeros(z.shape[:-1] + (tree.n_leaves,))
    psi = splitting_function(z[..., tree.feature], tree.center, tree.steepness)
    on_axis = tree.feature == axis
    dlog = np.concatenate((np.where(on_axis, tree.steepness * (1.0 - psi), 0.0),
                           np.where(on_axis, -tree.steepness * psi, 0.0), np.zeros(psi.shape[:-1] + (1,))), axis=-1)
    return phi * dlog[..., tree.paths].sum(axis=-1)


def stack_trees(trees: list[Tree], feature_offsets: list[int]) -> Tree:
    """Several networks' trees as one: features shifted by each network's offset into a concatenated input
    vector, paths renumbered into the concatenated columns ``[psi_all, 1 - psi_all, 1]``. The validities of the
    stacked tree, evaluated on the concatenated scaled inputs, are the networks' validities side by side."""
    j_all = sum(t.n_splits for t in trees)
    depth = max(t.paths.shape[1] for t in trees)
    blocks, base = [], 0
    for t in trees:
        j = t.n_splits
        p = t.paths
        g = np.where(p == 2 * j, 2 * j_all, np.where(p >= j, j_all + base + (p - j), base + p))
        pad = np.full((p.shape[0], depth - p.shape[1]), 2 * j_all, dtype=np.intp)
        blocks.append(np.hstack([g, pad]).astype(np.intp))
        base += j
    return Tree(np.concatenate([t.feature + off for t, off in zip(trees, feature_offsets)]).astype(np.intp),
                np.concatenate([t.center for t in trees]), np.concatenate([t.steepness for t in trees]),
                np.vstack(blocks))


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

    Attributes
    ----------
    tree : Tree
        The splits as flat arrays (rebuilt by :meth:`compile`).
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
        """Check the shapes and rebuild :attr:`tree`; call after changing the splits."""
        p, m = self.n_features, self.n_leaves
        if self.theta.shape != (m, p + 1) or self.lower.shape != (m, p) or self.upper.shape != (m, p):
            raise ValueError(f"inconsistent shapes: theta {self.theta.shape}, lower {self.lower.shape}, "
                             f"upper {self.upper.shape} for {p} features")
        if any(not 0 <= s.feature < p for s in self.splits):
            raise ValueError(f"a split divides an axis outside the {p} inputs")
        self.tree = Tree.from_splits(self.splits, m)

    def with_theta(self, theta: np.ndarray) -> "LocalModelNetwork":
        """The same structure with other local model parameters (scaled coordinates)."""
        return LocalModelNetwork(offset=self.offset.copy(), scale=self.scale.copy(),
                                 theta=np.array(theta, dtype=float), lower=self.lower.copy(), upper=self.upper.copy(),
                                 splits=[Split(s.feature, s.center, s.steepness, s.lower, s.upper)
                                         for s in self.splits],
                                 feature_names=list(self.feature_names) if self.feature_names else None)

    # ------------------------------------------------------------------ forward pass
    def transform(self, u: np.ndarray) -> np.ndarray:
        """Scaled inputs ``z = (u - offset) / scale``."""
        return (np.asarray(u, dtype=float) - self.offset) / self.scale

    def validity_scaled(self, z: np.ndarray) -> np.ndarray:
        """Validities (n, M) of scaled inputs ``z`` (n, p) (:func:`validities`)."""
        return validities(np.atleast_2d(z), self.tree)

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
        phi = validities(z, self.tree)
        f = self.theta[:, 0] + z @ self.theta[:, 1:].T
        return np.einsum("ij,ij->i", phi, f)

    def predict_one(self, u: np.ndarray) -> float:
        """Network output for one sample (eq. 1) without batch overhead."""
        z = (np.asarray(u, dtype=float) - self.offset) / self.scale
        phi = validities(z, self.tree)
        return float(phi @ (self.theta[:, 0] + self.theta[:, 1:] @ z))

    def validity_one_scaled(self, z: np.ndarray) -> np.ndarray:
        """Validities (M,) of one scaled sample ``z`` (p,)."""
        return validities(np.asarray(z, dtype=float), self.tree)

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
