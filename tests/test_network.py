import json

import numpy as np
import pytest

from online_lmn import LocalModelNetwork, ModelFileError, fit_hbt
from online_lmn.network import Split
from online_lmn.persistence import dump_json_atomic, load_json


def random_tree(rng, p=4, m=9):
    """A random axis-orthogonal tree built by dividing random leaves at random places."""
    theta = [rng.normal(size=p + 1)]
    lower, upper = [np.zeros(p)], [np.ones(p)]
    splits, where = [], [None]
    while len(theta) < m:
        leaf = int(rng.integers(len(theta)))
        a = int(rng.integers(p))
        c = float(rng.uniform(lower[leaf][a], upper[leaf][a]))
        j, new = len(splits), len(theta)
        splits.append(Split(a, c, float(rng.uniform(0.5, 50)), lower=~leaf, upper=~new))
        if where[leaf] is not None:
            sid, side = where[leaf]
            setattr(splits[sid], side, j)
        where[leaf] = (j, "lower")
        where.append((j, "upper"))
        theta.append(rng.normal(size=p + 1))
        lo, up = lower[leaf].copy(), upper[leaf].copy()
        up[a] = c
        lower.append(lower[leaf].copy())
        lower[-1][a] = c
        upper.append(upper[leaf].copy())
        upper[leaf] = up
        lower[leaf] = lo
    return LocalModelNetwork(offset=rng.normal(size=p), scale=rng.uniform(0.1, 10, p), theta=np.array(theta),
                             lower=np.array(lower), upper=np.array(upper), splits=splits)


@pytest.mark.parametrize("seed", range(20))
def test_partition_of_unity_random_trees(seed):
    rng = np.random.default_rng(seed)
    net = random_tree(rng, p=int(rng.integers(1, 7)), m=int(rng.integers(1, 25)))
    u = net.offset + net.scale * rng.uniform(-1, 2, (2000, net.n_features))  # inside and far outside the box
    phi = net.validity(u)
    assert phi.shape == (2000, net.n_leaves)
    assert np.all(phi >= 0) and np.all(phi <= 1)
    assert np.max(np.abs(phi.sum(axis=1) - 1.0)) < 1e-12


def test_partition_of_unity_of_trained_network(rng):
    u = rng.uniform(-3, 3, (1500, 3))
    y = np.sin(u[:, 0]) * u[:, 1] + rng.normal(0, 0.01, 1500)
    net, _ = fit_hbt(u, y, max_leaves=12, criterion="max_leaves")
    assert net.n_leaves == 12
    phi = net.validity(rng.uniform(-10, 10, (5000, 3)))
    assert np.max(np.abs(phi.sum(axis=1) - 1.0)) < 1e-12


def test_output_is_validity_weighted_sum_of_local_models(rng):
    net = random_tree(rng)
    u = rng.normal(size=(300, net.n_features))
    expected = (net.validity(u) * net.local_outputs(u)).sum(axis=1)  # eq. 1
    np.testing.assert_allclose(net.predict(u), expected, rtol=0, atol=1e-12)
    one = np.array([net.predict_one(row) for row in u])
    np.testing.assert_allclose(one, net.predict(u), rtol=0, atol=1e-12)


def test_physical_leaf_parameters_reproduce_local_models(rng):
    net = random_tree(rng)
    u = rng.normal(size=(50, net.n_features))
    w = net.leaf_parameters(physical=True)
    np.testing.assert_allclose(w[:, 0] + u @ w[:, 1:].T, net.local_outputs(u), atol=1e-9)
    lo, up = net.leaf_regions()
    assert np.all(up >= lo)


def test_json_round_trip_is_exact(rng, tmp_path):
    net = random_tree(rng, p=5, m=11)
    path = tmp_path / "net.json"
    net.save(path)
    back = LocalModelNetwork.load(path)
    assert back.to_dict() == net.to_dict()
    u = rng.normal(size=(500, 5)) * 3
    assert np.array_equal(back.predict(u), net.predict(u))


def test_corrupt_and_wrong_version_files_name_file_and_problem(rng, tmp_path):
    net = random_tree(rng)
    d = net.to_dict()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d)[:-20])
    with pytest.raises(ModelFileError, match=r"bad\.json.*corrupt JSON"):
        LocalModelNetwork.load(bad)
    dump_json_atomic(dict(d, version=2), bad)
    with pytest.raises(ModelFileError, match=r"bad\.json.*version 2 is not supported"):
        LocalModelNetwork.load(bad)
    with pytest.raises(ModelFileError, match=r"missing\.json: cannot read"):
        load_json(tmp_path / "missing.json", "online_lmn.LocalModelNetwork")
    d2 = dict(d, version=99)
    with pytest.raises(ModelFileError, match=r"m\.json.*version 99 is not supported"):
        LocalModelNetwork.from_dict(d2, source="m.json")
    d3 = dict(d, theta=d["theta"][:-1])
    with pytest.raises(ModelFileError, match=r"m\.json.*corrupt"):
        LocalModelNetwork.from_dict(d3, source="m.json")
    d4 = dict(d, scale=[float("nan")] * len(d["scale"]))
    with pytest.raises(ModelFileError, match="non-finite"):
        LocalModelNetwork.from_dict(d4, source="m.json")


def test_introspection_describes_splits(rng):
    u = rng.uniform(0, 10, (800, 2))
    y = np.where(u[:, 0] > 5, u[:, 1], -u[:, 1])
    net, _ = fit_hbt(u, y, max_leaves=2, criterion="max_leaves", feature_names=["a", "b"])
    (s,) = net.describe_splits()
    assert s["name"] == "a" and abs(s["position"] - (u[:, 0].min() + u[:, 0].max()) / 2) < 1e-9
    phi = net.validity([[9.0, 1.0]])[0]
    expected = 1 / (1 + np.exp(-(9.0 - s["position"]) / s["width"]))  # eq. 13 in physical units
    assert phi[1] == pytest.approx(expected, rel=1e-12) and phi[1] > 0.9
