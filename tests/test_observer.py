"""The yaw rate's virtual sensor corrected by the ay network's residual (online_lmn.observer): the formula, reported
but not fed back, offline equal to online, what it corrects, and where it does not apply."""

import math

import numpy as np
import pytest

import online_lmn
from online_lmn import OnlineIdentifier, VehicleIdentifier
from online_lmn.envelope import saturate
from online_lmn.freerun import _row_bounds
from online_lmn.narx import narx_design
from online_lmn.observer import EPS, Correction, corrected, corrections
from online_lmn.studies import split_train_test


@pytest.fixture(scope="module")
def drive():
    return split_train_test(online_lmn.simulate(1500, seed=3, scenario="default"))


@pytest.fixture(scope="module")
def model(drive):
    return VehicleIdentifier("extended").fit(drive[0])


def _biased(model, output, bias, train):
    """``model`` with every leaf of ``output``'s network off by ``bias`` (partition of unity: so is the network),
    and its virtual sensors' error variances measured again on the training drive, as a fit of it would."""
    out = VehicleIdentifier.from_dict(model.to_dict())
    theta = out.networks_[output].theta.copy()
    theta[:, 0] += bias
    out.networks_[output] = out.networks_[output].with_theta(theta)
    out.virtual_sensor_var_ = out._virtual_sensor_var([out._signals(train, out.max_lag_ + 1)[1]], out.max_lag_)
    return out


def test_the_update_is_one_scalar_kalman_step():
    c = Correction("ay", prior_var=1e-4, noise_var=4e-3)
    h = 15.0  # d ay_hat / d r
    f0, measured = 2.0, 2.3
    got = corrected(0.10, f0 + h * EPS, f0 - h * EPS, measured, c)
    gain = 1e-4 * h / (h * h * 1e-4 + 4e-3)
    assert got == pytest.approx(0.10 + gain * (measured - f0), rel=1e-9)
    assert corrected(0.10, f0, f0, measured, c) == pytest.approx(0.10)  # ay blind to r: nothing to correct
    assert corrected(0.10, math.nan, f0, measured, c) == 0.10


def test_only_the_yaw_rate_is_corrected_and_only_where_ay_reads_it(model, drive):
    fixes = model.corrections_
    assert list(fixes) == ["yaw_rate"] and fixes["yaw_rate"].reader == "ay"
    assert fixes["yaw_rate"].prior_var == model.virtual_sensor_var_["yaw_rate"] > 0
    assert fixes["yaw_rate"].noise_var == model.noise_var_["ay"] > 0
    assert VehicleIdentifier.from_dict(model.to_dict()).set_params(observer=False).corrections_ == {}
    paper = VehicleIdentifier("paper").fit(drive[0])  # its ay has no same-tick yaw rate: nothing to read it by
    assert paper.virtual_sensor_var_["yaw_rate"] > 0 and paper.corrections_ == {}
    assert corrections(model.specs_, {"yaw_rate": math.nan}, model.noise_var_) == {}


def test_the_correction_is_reported_not_fed_back(model, drive):
    """The corrected run is the uncorrected run plus, row by row, the update evaluated on the uncorrected run's
    own history: nothing of a correction reaches the next row."""
    test = drive[1]
    lag = model.max_lag_
    plain = VehicleIdentifier.from_dict(model.to_dict()).set_params(observer=False)
    r_u = plain.predict(test, "virtual-sensor")["yaw_rate"].to_numpy()
    got = model.predict(test, "virtual-sensor")["yaw_rate"].to_numpy()
    signals = {c: test[c].to_numpy(float) for c in test.columns if c != "t"}
    net, spec, fix = model.networks_["ay"], model.specs_["ay"], model.corrections_["yaw_rate"]
    s = dict(signals, yaw_rate=np.concatenate((signals["yaw_rate"][:lag], r_u[lag:])))  # the uncorrected history
    same_tick = [j for j, t in enumerate(spec.terms) if ("yaw_rate", 0, 1) in t.parts]
    assert len(same_tick) == 3  # yaw_rate(k), vx(k)*yaw_rate(k), |vx(k)*yaw_rate(k)|
    at = []
    for step in (EPS, -EPS):
        u = narx_design(s, spec, lag)
        moved = dict(s, yaw_rate=s["yaw_rate"] + step)  # only the same-tick value may move: take those columns
        u[:, same_tick] = narx_design(moved, spec, lag)[:, same_tick]
        at.append(net.predict(u))
    lo, hi = _row_bounds("yaw_rate", model.bounds_, model.kinematic_bands_, signals, ("yaw_rate",), lag)
    want = [saturate(corrected(r, p, m, a, fix), lo_, hi_)[0]
            for r, p, m, a, lo_, hi_ in zip(r_u[lag:], at[0], at[1], signals["ay"][lag:], lo, hi)]
    np.testing.assert_allclose(got[lag:], want, rtol=0, atol=1e-12)
    assert np.max(np.abs(got[lag:] - r_u[lag:])) > 1e-4  # it did correct


def test_a_biased_yaw_network_is_pulled_back_by_the_working_ay_sensor_offline_and_online(model, drive):
    """A yaw-rate network off by 0.005 rad/s a step everywhere, which its own lags build up (the uncorrected virtual
    sensor's RMSE 0.0125 rad/s, six sensor sigmas, against 0.0024 unbiased): the corrected one takes a third of
    that off (0.0080); the online identifier, yaw-rate column blanked, gives the same estimates, all valid."""
    test = drive[1].iloc[:300].reset_index(drop=True)
    lag = model.max_lag_
    biased = _biased(model, "yaw_rate", 0.005, drive[0])
    truth = test["yaw_rate"].to_numpy()[lag:]
    got = biased.predict(test, "virtual-sensor")["yaw_rate"].to_numpy()[lag:]
    plain = VehicleIdentifier.from_dict(biased.to_dict()).set_params(observer=False)
    uncorrected = plain.predict(test, "virtual-sensor")["yaw_rate"].to_numpy()[lag:]
    rmse = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rmse(uncorrected - truth) > 0.01
    assert rmse(got - truth) < 0.7 * rmse(uncorrected - truth)
    online = OnlineIdentifier(biased, learn=False)
    est = []
    for i, row in enumerate(test.to_dict("records")):
        if i >= lag:
            row["yaw_rate"] = float("nan")
        est.append(online.step(row)["yaw_rate"])
    np.testing.assert_allclose([e.value for e in est[lag:]], got, rtol=0, atol=1e-9)
    assert all(e.mode == "virtual-sensor" and e.valid for e in est[lag:])


def test_the_virtual_sensor_variance_is_saved_and_an_older_file_runs_uncorrected(model):
    d = model.to_dict()
    assert d["version"] == 5
    back = VehicleIdentifier.from_dict(d)
    assert back.virtual_sensor_var_ == model.virtual_sensor_var_ and back.corrections_ == model.corrections_
    old = VehicleIdentifier.from_dict(model.to_dict())
    old_d = old.to_dict()
    old_d["version"] = 3
    del old_d["params"]["observer"], old_d["params"]["mirror"]
    for o in old_d["outputs"].values():
        del o["virtual_sensor_var"]
    legacy = VehicleIdentifier.from_dict(old_d)
    assert legacy.virtual_sensor_var_ == {} and legacy.corrections_ == {}


def test_an_online_state_learned_on_a_version_3_model_resumes_on_it(model, drive, tmp_path):
    """The upgrade adds fields to the model's JSON, and so changes its fingerprint: a state saved beside a version-3
    model by the release before still resumes on that model file as loaded, and on no other model."""
    import json

    from online_lmn import ModelFileError
    old_d = model.to_dict()
    old_d["version"] = 3
    del old_d["params"]["observer"], old_d["params"]["mirror"]
    for o in old_d["outputs"].values():
        del o["virtual_sensor_var"]
    (tmp_path / "model.json").write_text(json.dumps(old_d))
    legacy = VehicleIdentifier.load(tmp_path / "model.json")
    online = OnlineIdentifier(legacy)
    for row in drive[1].iloc[:20].to_dict("records"):
        online.step(row)
    online.save(tmp_path / "state.json")
    state = json.loads((tmp_path / "state.json").read_text())
    from online_lmn.persistence import _fingerprint
    state["model_sha256"] = _fingerprint(old_d)  # as the release before named its model
    (tmp_path / "state.json").write_text(json.dumps(state))
    back = OnlineIdentifier.load(tmp_path / "state.json", VehicleIdentifier.load(tmp_path / "model.json"))
    np.testing.assert_array_equal(back.leaves_.theta_, online.leaves_.theta_)
    changed = VehicleIdentifier.load(tmp_path / "model.json")
    changed.networks_["ay"] = changed.networks_["ay"].with_theta(changed.networks_["ay"].theta * 1.01)
    for other in (changed, model):  # changed since it was loaded; the same fit, not loaded from that file
        with pytest.raises(ModelFileError, match="another model"):
            OnlineIdentifier.load(tmp_path / "state.json", other)
