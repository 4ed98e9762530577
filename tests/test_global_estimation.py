"""Global estimation of the leaves (online_lmn.wls.global_least_squares): the least-squares fit of the blend, and
vx's network estimated so by default when trained for free run."""

import numpy as np
import pytest

from online_lmn import VehicleIdentifier, wls
from online_lmn.exceptions import ConfigurationError
from online_lmn.hbt import _design
from online_lmn.narx import narx_design
from online_lmn.simulator import simulate
from online_lmn.stability import STABILITY_MARGIN, ARPart, spectral_radius
from online_lmn.wls import global_least_squares, weighted_least_squares


def _blend(rng, n=600):
    """Two overlapping leaves (a wide sigmoid along z0) and a blend of them with known parameters."""
    z = rng.uniform(0, 1, (n, 2))
    psi = 1.0 / (1.0 + np.exp(-(z[:, 0] - 0.5) / 0.15))
    phi = np.column_stack([psi, 1.0 - psi])
    theta = np.array([[0.5, 2.0, -1.0], [-0.3, -1.5, 0.8]])
    r = _design(z)
    return r, phi, theta, np.einsum("nm,nm->n", phi, r @ theta.T)


def _sse(r, phi, theta, y):
    return float(np.sum((y - np.einsum("nm,nm->n", phi, r @ theta.T)) ** 2))


def test_it_recovers_a_blend_that_local_estimation_cannot(rng):
    r, phi, theta, y = _blend(rng)
    every = np.ones(3, dtype=bool)
    got = global_least_squares(r, phi, y, np.zeros_like(theta), every, ridge=0.0)
    np.testing.assert_allclose(got, theta, atol=1e-9)
    local = np.array([weighted_least_squares(r, y, phi[:, i], 0.0)[0] for i in range(2)])
    assert np.abs(local - theta).max() > 0.1  # each leaf fitted alone takes up its neighbour's share
    assert _sse(r, phi, local, y) > 1e3 * max(_sse(r, phi, got, y), 1e-20)


def test_held_columns_keep_their_values_and_the_rest_fits_the_blend_around_them(rng):
    r, phi, theta, y = _blend(rng)
    y = y + rng.normal(0, 0.05, len(y))
    start = theta + 0.3  # column 1 held off its true value
    free = np.array([True, False, True])
    got = global_least_squares(r, phi, y, start, free)
    np.testing.assert_array_equal(got[:, 1], start[:, 1])
    # the least squares over the free columns: the residual is orthogonal to each leaf's free regressors
    resid = y - np.einsum("nm,nm->n", phi, r @ got.T)
    x = (phi[:, :, None] * r[:, None, free]).reshape(len(y), -1)
    assert np.abs(x.T @ resid).max() < 1e-6 * np.abs(x.T @ y).max()
    local = np.array([weighted_least_squares(r, y, phi[:, i])[0] for i in range(2)])
    local[:, 1] = start[:, 1]
    assert _sse(r, phi, got, y) < _sse(r, phi, local, y)


def test_the_row_blocks_sum_to_the_whole(rng, monkeypatch):
    r, phi, theta, y = _blend(rng, n=101)
    y = y + rng.normal(0, 0.05, len(y))
    free = np.array([True, True, False])
    whole = global_least_squares(r, phi, y, theta, free)
    monkeypatch.setattr(wls, "_CHUNK", 7)
    np.testing.assert_allclose(global_least_squares(r, phi, y, theta, free), whole, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def city_drive():
    """A drive on which vx's global estimate pays on the hold-out (development seed 1217, rear-wheel drive)."""
    from online_lmn.studies import split_train_test
    return split_train_test(simulate(2500, seed=1217, scenario="city", params="rwd"))[0]


def test_vx_is_estimated_globally_where_it_pays_on_the_hold_out(city_drive):
    glob_fit = VehicleIdentifier("extended", drive="rwd").fit(city_drive)
    local_fit = VehicleIdentifier("extended", drive="rwd", estimation="local").fit(city_drive)
    report = glob_fit.training_report_
    assert (report["vx"]["estimation"], report["ay"]["estimation"], report["yaw_rate"]["estimation"]) \
        == ("global", "local", "local")
    assert report["vx"]["holdout_free_run_rmse_global"] < report["vx"]["holdout_free_run_rmse_local"]
    assert report["vx"]["holdout_virtual_sensor_rmse"] == report["vx"]["holdout_free_run_rmse_global"]
    assert local_fit.training_report_["vx"]["estimation"] == "local"
    glob, loc, spec = glob_fit.networks_["vx"], local_fit.networks_["vx"], glob_fit.specs_["vx"]
    assert glob.splits == loc.splits and glob.n_leaves == loc.n_leaves > 1
    ar = [1 + j for j in ARPart.from_spec(spec).columns]
    np.testing.assert_array_equal(glob.theta[:, ar], loc.theta[:, ar])  # the own lags as fitted: still stable
    a = ARPart.from_spec(spec).coefficients(glob.theta, glob.scale)
    assert spectral_radius(a).max() <= 1.0 - STABILITY_MARGIN["vx"] + 1e-9
    assert np.abs(glob.theta - loc.theta).max() > 1e-3
    for o in ("ay", "yaw_rate"):  # the other networks as they were
        assert glob_fit.networks_[o].to_dict() == local_fit.networks_[o].to_dict()
    # the blend's one-step residual on the training rows is the least over the free columns: lower than local's
    assert glob_fit.noise_var_["vx"] < local_fit.noise_var_["vx"]
    lag = glob_fit.max_lag_
    u = narx_design({c: city_drive[c].to_numpy(float) for c in city_drive.columns if c != "t"}, spec, lag)
    resid = city_drive["vx"].to_numpy()[lag:] - glob.predict(u)
    assert np.mean(resid ** 2) == pytest.approx(glob_fit.noise_var_["vx"], rel=1e-9)


def test_where_it_does_not_pay_the_local_estimate_stays(fitted_extended):
    report = fitted_extended.training_report_["vx"]  # the default data's: the hold-out says no
    assert fitted_extended.get_params()["estimation"] == "auto" and report["estimation"] == "local"
    assert report["holdout_free_run_rmse_global"] >= report["holdout_free_run_rmse_local"]
    assert report["holdout_free_run_rmse_local"] == report["holdout_virtual_sensor_rmse"]  # the network kept


def test_without_a_hold_out_it_applies_to_every_output_asked(train_test):
    m = VehicleIdentifier("paper", training="one-step", criterion="aicc", estimation="global").fit(train_test[0])
    for o, r in m.training_report_.items():
        assert r["estimation"] == "global" and "holdout_free_run_rmse_global" not in r, o


def test_the_paper_s_training_and_older_files_estimate_locally(train_test, fitted_extended):
    one_step = VehicleIdentifier("paper", training="one-step").fit(train_test[0])  # the paper's method: eq. 4
    assert {r["estimation"] for r in one_step.training_report_.values()} == {"local"}
    d = fitted_extended.to_dict()
    assert d["version"] == 6 and d["params"]["estimation"] == "auto"
    assert VehicleIdentifier.from_dict(d).get_params()["estimation"] == "auto"
    d["version"] = 5
    del d["params"]["estimation"]
    assert VehicleIdentifier.from_dict(d).get_params()["estimation"] == "local"


@pytest.mark.parametrize("bad", ["globally", {"vx": "both"}, {"speed": "global"}, 3])
def test_a_bad_estimation_is_refused_by_name(bad, train_test):
    with pytest.raises(ConfigurationError, match="estimation"):
        VehicleIdentifier("extended", estimation=bad).fit(train_test[0])


def test_online_each_network_learns_by_the_error_its_leaves_were_estimated_with(city_drive):
    from online_lmn import OnlineIdentifier
    ident = VehicleIdentifier("extended", drive="rwd").fit(city_drive.iloc[:1200])
    assert ident.training_report_["vx"]["estimation"] == "global"  # (and ay's and the yaw rate's local)
    rows = city_drive.iloc[1200:1400]
    runs = {e: OnlineIdentifier(ident, error=e).run(rows) for e in ("auto", "local", "global")}
    assert OnlineIdentifier(ident).error == "auto"
    # every sensor measured: each network learns from measured regressors alone, so each follows its own rule
    np.testing.assert_array_equal(runs["auto"]["vx"], runs["global"]["vx"])
    assert not np.allclose(runs["auto"]["vx"], runs["local"]["vx"])
    for o in ("ay", "yaw_rate"):
        np.testing.assert_array_equal(runs["auto"][o], runs["local"][o])
