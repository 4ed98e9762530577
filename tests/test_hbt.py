import numpy as np
import pytest

from online_lmn import ConfigurationError, LMNRegressor, fit_hbt
from online_lmn.wls import weighted_least_squares


def two_regime(rng, n=3000):
    u = rng.uniform([0, -2, 10], [1, 2, 30], (n, 3))
    mid = 20.0  # centre of axis 2's range: where HBT's halving must put the first split
    # two linear regimes that meet at u2 = mid (a kink): slope 0 along u2 below, 2 above
    y = 1.0 + 3.0 * u[:, 0] - u[:, 1] + 2.0 * np.maximum(u[:, 2] - mid, 0.0)
    return u, y + rng.normal(0, 0.01, n)


def test_hbt_finds_split_of_two_regime_function(rng):
    u, y = two_regime(rng)
    net, hist = fit_hbt(u, y, max_leaves=2, criterion="max_leaves")
    (split,) = net.describe_splits()
    assert split["feature"] == 2
    centre = (u[:, 2].min() + u[:, 2].max()) / 2
    assert split["position"] == pytest.approx(centre, abs=1e-9)
    assert abs(centre - 20.0) < 0.05
    assert hist.train_rmse[1] < 0.5 * hist.train_rmse[0]
    # each leaf recovers its regime's local model (slope along u2: 0 below, 2 above; others as in both regimes)
    w = net.leaf_parameters()
    lo, up = net.leaf_regions()
    upper_leaf = int(np.argmax(lo[:, 2]))
    lower_leaf = 1 - upper_leaf
    # (the soft transition, width smoothness x 10 = 2.5 around the kink, blurs them towards each other)
    assert 1.2 < w[upper_leaf, 3] < 2.2
    assert -0.2 < w[lower_leaf, 3] < 0.5
    np.testing.assert_allclose(w[:, 1:3], [[3.0, -1.0], [3.0, -1.0]], atol=0.2)


def test_wls_equals_closed_form(rng):
    r = np.column_stack([np.ones(400), rng.normal(size=(400, 4))])
    y = rng.normal(size=400)
    w = rng.uniform(0, 1, 400)
    theta, info = weighted_least_squares(r, y, w, ridge=0.0)
    d = np.diag(w)
    closed = np.linalg.inv(r.T @ d @ r) @ r.T @ d @ y  # eq. 4 literally
    np.testing.assert_allclose(theta, closed, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(info, r.T @ d @ r, rtol=1e-12)


def test_only_the_two_new_leaves_are_re_estimated(rng):
    u = rng.uniform(-1, 1, (2000, 2))
    y = np.abs(u[:, 0]) + u[:, 1] ** 2
    net3, _ = fit_hbt(u, y, max_leaves=3, criterion="max_leaves")
    net4, h4 = fit_hbt(u, y, max_leaves=4, criterion="max_leaves")
    # leaf indices are stable: the divided leaf keeps its index (lower child) and the upper child is appended
    changed = [i for i in range(3) if not np.array_equal(net3.theta[i], net4.theta[i])]
    assert len(changed) == 1
    assert net4.n_leaves == 4


def test_same_data_same_model(rng):
    u, y = two_regime(rng, 1500)
    a, _ = fit_hbt(u, y, max_leaves=6)
    b, _ = fit_hbt(u, y, max_leaves=6)
    assert a.to_dict() == b.to_dict()


def test_validation_keeps_the_best_network_and_stops(rng):
    u = rng.uniform(-1, 1, (1200, 2))
    y = u[:, 0] + rng.normal(0, 0.3, 1200)  # linear truth in heavy noise: extra leaves only fit noise
    net, hist = fit_hbt(u, y, max_leaves=20, patience=3)
    assert hist.n_leaves[-1] < 20  # patience stopped the growth
    assert net.n_leaves == hist.selected
    v = np.array(hist.validation_rmse)
    assert v[hist.selected - 1] <= v.min() / (1 - 0.005) + 1e-15


def test_the_selected_network_is_refitted_on_every_row(rng):
    # the process moves in the last fifth (the hold-out): a refit network has learned it, the grown one has not
    n = 2000
    u = rng.uniform(-1, 1, (n, 2))
    y = np.abs(u[:, 0]) + u[:, 1] + rng.normal(0, 0.05, n)
    y[int(0.8 * n):] += 0.5
    net, hist = fit_hbt(u, y, max_leaves=6, refit=True)
    grown, hist_g = fit_hbt(u, y, max_leaves=6)
    assert hist.selected == hist_g.selected == net.n_leaves > 1
    assert grown.to_dict() == hist.selected_network.to_dict()  # the history keeps it as grown
    assert net.splits == grown.splits
    np.testing.assert_array_equal(net.offset, grown.offset)  # the partition's scaling: the fit rows' as before
    # every leaf is the WLS on all rows with the network's validities (eq. 4)
    phi = net.validity(u)
    r = np.column_stack([np.ones(n), net.transform(u)])
    for i in range(net.n_leaves):
        np.testing.assert_allclose(net.theta[i], weighted_least_squares(r, y, phi[:, i], 1e-8)[0], atol=1e-9)
    recent = slice(int(0.8 * n), n)
    shift = lambda m: float(np.mean(m.predict(u[recent]) - y[recent]))  # noqa: E731
    assert shift(grown) == pytest.approx(-0.5, abs=0.03)  # fitted before the change
    assert shift(net) == pytest.approx(-0.4, abs=0.03)  # least squares over all rows: a fifth of them moved 0.5


def test_aicc_uses_effective_parameters(rng):
    u, y = two_regime(rng, 1500)
    net, hist = fit_hbt(u, y, max_leaves=8, criterion="aicc")
    assert hist.effective_parameters[0] == pytest.approx(4.0, abs=1e-4)  # one linear model with 3 inputs
    assert all(np.diff(hist.effective_parameters) > 0)
    assert net.n_leaves == hist.n_leaves[int(np.argmin(hist.aicc))]
    assert net.n_leaves >= 2


def test_split_features_restrict_the_partition(rng):
    u, y = two_regime(rng, 1500)
    net, _ = fit_hbt(u, y, max_leaves=5, criterion="max_leaves", split_features=[0, 1])
    assert {s.feature for s in net.splits} <= {0, 1}


@pytest.mark.parametrize("kw", [{"max_leaves": 0}, {"criterion": "bic"}, {"smoothness": 0},
                                {"validation_fraction": 1.5}, {"split_features": [7]}])
def test_bad_hyperparameters_raise(rng, kw):
    u, y = two_regime(rng, 200)
    with pytest.raises(ConfigurationError):
        fit_hbt(u, y, **kw)


def test_regressor_follows_sklearn_contract(rng):
    u, y = two_regime(rng, 1000)
    model = LMNRegressor(max_leaves=4)
    assert model.get_params()["max_leaves"] == 4
    model.set_params(max_leaves=3)
    assert model.max_leaves == 3
    with pytest.raises(AttributeError, match="not fitted"):  # ours and scikit-learn's NotFittedError both are
        model.predict(u)
    model.fit(u, y)
    assert model.n_features_in_ == 3 and model.n_leaves_ <= 3
    assert model.score(u, y) > 0.9


def test_regressor_without_sklearn(monkeypatch, rng):
    import online_lmn.estimator as est
    monkeypatch.setattr(est, "_HAVE_SKLEARN", False)
    u, y = two_regime(rng, 600)
    m = est.LMNRegressor(max_leaves=3).fit(u, y)
    assert m.predict(u).shape == (600,)
    with pytest.raises(ValueError, match="features"):
        m.predict(u[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        est.LMNRegressor().fit(np.full((10, 2), np.nan), np.zeros(10))


def test_sklearn_estimator_checks_pass():
    pytest.importorskip("sklearn")
    import warnings

    from sklearn.utils.estimator_checks import check_estimator
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = check_estimator(LMNRegressor(), on_fail=None)
    failed = [(r["check_name"], str(r["exception"])[:200]) for r in results if r["status"] == "failed"]
    assert not failed
    assert len(results) > 30


def test_runs_without_scikit_learn():
    """The in-vehicle runtime does not need scikit-learn: block it and use the estimator contract."""
    import subprocess
    import sys
    code = ("import sys; sys.modules['sklearn'] = None\n"
            "import numpy as np, online_lmn\n"
            "X = np.random.default_rng(0).uniform(-1, 1, (400, 2)); y = np.abs(X[:, 0])\n"
            "m = online_lmn.LMNRegressor(max_leaves=4).fit(X, y)\n"
            "assert m.get_params()['max_leaves'] == 4 and m.clone().get_params() == m.get_params()\n"
            "assert m.score(X, y) > 0.8 and 'LMNRegressor(' in repr(m)\n"
            "try:\n    online_lmn.LMNRegressor().predict(X)\nexcept online_lmn.NotFittedError:\n    print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
