"""Virtual sensors corrected by the ay network's residual (online_lmn.observer): the formulas; the yaw rate's reported
but not fed back, vx's fed back with a growing, capped variance; offline equal to online, a state resumed mid-dropout,
what they correct, and where they do not apply."""

import math

import numpy as np
import pytest

import online_lmn
from online_lmn import OnlineIdentifier, VehicleIdentifier
from online_lmn.envelope import saturate
from online_lmn.freerun import _row_bounds
from online_lmn.narx import narx_design
from online_lmn.observer import EPS, Correction, corrected, corrections, updated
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


def _rmse(e) -> float:
    return float(np.sqrt(np.mean(e ** 2)))


def _virtual_sensors_of_a_biased(model, output, bias, train, test):
    """``model`` with ``output``'s network off by ``bias`` (:func:`_biased`), and over ``test`` from its first
    estimated row: the measured output, its virtual sensor as published and uncorrected (``observer=False``)."""
    biased = _biased(model, output, bias, train)
    lag = model.max_lag_
    plain = VehicleIdentifier.from_dict(biased.to_dict()).set_params(observer=False)
    return (biased, test[output].to_numpy()[lag:], biased.predict(test, "virtual-sensor")[output].to_numpy()[lag:],
            plain.predict(test, "virtual-sensor")[output].to_numpy()[lag:])


def test_the_update_is_one_scalar_kalman_step():
    c = Correction("ay", prior_var=1e-4, noise_var=4e-3)
    h = 15.0  # d ay_hat / d r
    f0, measured = 2.0, 2.3
    got = corrected(0.10, f0 + h * EPS, f0 - h * EPS, measured, c)
    gain = 1e-4 * h / (h * h * 1e-4 + 4e-3)
    assert got == pytest.approx(0.10 + gain * (measured - f0), rel=1e-9)
    assert corrected(0.10, f0, f0, measured, c) == pytest.approx(0.10)  # ay blind to r: nothing to correct
    assert corrected(0.10, math.nan, f0, measured, c) == 0.10


def test_the_fed_back_update_grows_its_variance_to_the_cap_and_shrinks_it_by_one_minus_k_h():
    c = Correction("ay", prior_var=0.05, noise_var=4e-3, process_var=2e-4)
    assert c.fed_back and not Correction("ay", 1e-4, 4e-3).fed_back
    assert c.predicted_var(0.0) == pytest.approx(2e-4) and c.predicted_var(0.0499) == 0.05  # capped
    assert Correction("ay", 1e-4, 4e-3).predicted_var(0.3) == 1e-4  # a fixed prior ignores the last variance
    h, f0, measured, p = 0.3, 2.0, 2.1, 0.01  # ay's sensitivity to vx in a gentle turn (~ the yaw rate)
    value, after = updated(20.0, f0 + h * EPS, f0 - h * EPS, measured, c, p)
    gain = p * h / (h * h * p + 4e-3)
    assert value == pytest.approx(20.0 + gain * (measured - f0), rel=1e-12)
    assert after == pytest.approx((1.0 - gain * h) * p, rel=1e-9) and 0.0 < after < p
    assert updated(20.0, math.nan, f0, measured, c, p) == (20.0, p)  # nothing finite to update from
    assert updated(20.0, f0, f0, measured, c, p) == pytest.approx((20.0, p))  # ay blind to vx: nothing learned


def test_the_yaw_rate_and_vx_are_corrected_and_only_where_ay_reads_them(model, drive):
    fixes = model.corrections_
    assert sorted(fixes) == ["vx", "yaw_rate"] and {f.reader for f in fixes.values()} == {"ay"}
    assert fixes["yaw_rate"].prior_var == model.virtual_sensor_var_["yaw_rate"] > 0
    assert fixes["yaw_rate"].noise_var == fixes["vx"].noise_var == model.noise_var_["ay"] > 0
    assert not fixes["yaw_rate"].fed_back
    assert fixes["vx"].fed_back and fixes["vx"].process_var == model.noise_var_["vx"] > 0  # its growth a tick
    assert fixes["vx"].prior_var == model.virtual_sensor_var_["vx"] > 0  # its cap
    assert VehicleIdentifier.from_dict(model.to_dict()).set_params(observer=False).corrections_ == {}
    paper = VehicleIdentifier("paper").fit(drive[0])  # its ay reads neither at the same tick: nothing to read by
    assert paper.virtual_sensor_var_["yaw_rate"] > 0 and paper.corrections_ == {}
    assert list(corrections(model.specs_, {"yaw_rate": math.nan, "vx": 0.1}, model.noise_var_)) == ["vx"]
    assert list(corrections(model.specs_, model.virtual_sensor_var_, {"ay": 4e-3, "vx": 0.0})) == ["yaw_rate"]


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


def test_the_vx_correction_is_fed_back_with_its_variance_carried_from_row_to_row(model, drive):
    """vx's published virtual sensor is its history: each row is the network's estimate from the corrected rows
    before it, then one update whose variance grew from the row before's by ``q``, capped (0 before the dropout),
    with ``h`` the sensitivity of ay's network to a shift of every vx it reads (this row's estimate and the
    corrected history)."""
    test = drive[1]
    lag = model.max_lag_
    got = model.predict(test, "virtual-sensor")["vx"].to_numpy()
    signals = {c: test[c].to_numpy(float) for c in test.columns if c != "t"}
    s = dict(signals, vx=np.concatenate((signals["vx"][:lag], got[lag:])))  # the corrected history
    lo, hi = _row_bounds("vx", model.bounds_, model.kinematic_bands_, signals, ("vx",), lag)
    raw = [saturate(v, a, b)[0] for v, a, b in
           zip(model.networks_["vx"].predict(narx_design(s, model.specs_["vx"], lag)), lo, hi)]
    net, spec, fix = model.networks_["ay"], model.specs_["ay"], model.corrections_["vx"]
    same_tick = [j for j, t in enumerate(spec.terms) if ("vx", 0, 1) in t.parts]
    assert same_tick  # vx(k)*yaw_rate(k) among them, and none reads an earlier vx as well:
    assert not any(sig == "vx" and lag > 0 for j in same_tick for sig, lag, _ in spec.terms[j].parts)
    now = np.concatenate((s["vx"][:lag], raw))  # this row's vx: the network's estimate, before the update
    at = []
    for step in (EPS, -EPS):
        u = narx_design(dict(s, vx=s["vx"] + step), spec, lag)
        u[:, same_tick] = narx_design(dict(s, vx=now + step), spec, lag)[:, same_tick]
        at.append(net.predict(u))
    var, want, variances = 0.0, [], []
    for v, p, m, a, lo_, hi_ in zip(raw, at[0], at[1], signals["ay"][lag:], lo, hi):
        fixed, var = updated(v, p, m, a, fix, fix.predicted_var(var))
        want.append(saturate(fixed, lo_, hi_)[0])
        variances.append(var)
    np.testing.assert_allclose(got[lag:], want, rtol=0, atol=1e-9)
    assert np.max(np.abs(np.asarray(want) - raw)) > 1e-3  # it did correct
    assert variances[0] <= fix.process_var < max(variances) <= fix.prior_var  # from 0, grown, capped
    plain = VehicleIdentifier.from_dict(model.to_dict()).set_params(observer=False)
    assert np.max(np.abs(plain.predict(test, "virtual-sensor")["vx"].to_numpy()[lag:] - got[lag:])) > 1e-3


def test_a_drifting_vx_network_is_pulled_back_by_the_working_ay_sensor_offline_and_online(model, drive, tmp_path):
    """A vx network whose leaves are all off by 5 mm/s a tick (its drag's pole holds the drift to about 1 m/s, an
    RMSE of 0.71 m/s over the 450 test rows uncorrected): the working ay sensor halves that (0.37) as the car turns
    and the drift shows in ay. The online identifier, vx blanked, gives the same estimates, all valid; a state saved
    mid-dropout resumes them, variance and all, bit for bit; when the sensor returns the variance is back to 0."""
    test = drive[1]
    lag = model.max_lag_
    drifting, truth, got, uncorrected = _virtual_sensors_of_a_biased(model, "vx", 0.005, drive[0], test)
    assert _rmse(uncorrected - truth) > 0.5
    assert _rmse(got - truth) < 0.6 * _rmse(uncorrected - truth)
    rows = test.to_dict("records")
    for i in range(lag, len(rows)):
        rows[i]["vx"] = float("nan")
    rows += [dict(r, vx=v) for r, v in zip(test.iloc[:20].to_dict("records"), test["vx"].iloc[:20])]  # it returns
    whole = OnlineIdentifier(drifting, learn=False)
    est = [whole.step(r)["vx"] for r in rows]
    np.testing.assert_allclose([e.value for e in est[lag:len(test)]], got, rtol=0, atol=1e-9)
    assert all(e.mode == "virtual-sensor" and e.valid for e in est[lag:len(test)])
    assert est[-1].mode == "one-step" and whole.correction_var_ == [0.0, 0.0, 0.0]
    first = OnlineIdentifier(drifting, learn=False)
    head = [first.step(r)["vx"] for r in rows[:400]]
    assert first.correction_var_[first.outputs.index("vx")] > 0.0
    first.save(tmp_path / "state.json")
    resumed = OnlineIdentifier.load(tmp_path / "state.json", drifting)
    assert head + [resumed.step(r)["vx"] for r in rows[400:]] == est


def test_a_corrupt_or_missing_correction_variance_in_a_state(model, drive, tmp_path):
    """A negative or null variance is refused, naming it; a state without one (saved before it existed) resumes
    with the variance at 0."""
    import json

    from online_lmn import ModelFileError
    online = OnlineIdentifier(model, learn=False)
    for i, row in enumerate(drive[1].iloc[:30].to_dict("records")):
        online.step(dict(row, vx=float("nan")) if i >= model.max_lag_ else row)
    online.save(tmp_path / "state.json")
    d = json.loads((tmp_path / "state.json").read_text())
    assert d["state"]["correction_var"][online.outputs.index("vx")] > 0.0
    for bad in (-1.0, None):
        d["state"]["correction_var"][0] = bad
        (tmp_path / "bad.json").write_text(json.dumps(d))
        with pytest.raises(ModelFileError, match=r"bad\.json: corrupt online state.*'correction_var'"):
            OnlineIdentifier.load(tmp_path / "bad.json", model)
    del d["state"]["correction_var"]
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert OnlineIdentifier.load(tmp_path / "old.json", model).correction_var_ == [0.0, 0.0, 0.0]


def test_a_biased_yaw_network_is_pulled_back_by_the_working_ay_sensor_offline_and_online(model, drive):
    """A yaw-rate network off by 0.005 rad/s a step everywhere, which its own lags build up (the uncorrected virtual
    sensor's RMSE 0.0125 rad/s, six sensor sigmas, against 0.0024 unbiased): the corrected one takes a third of
    that off (0.0080); the online identifier, yaw-rate column blanked, gives the same estimates, all valid."""
    test = drive[1].iloc[:300].reset_index(drop=True)
    lag = model.max_lag_
    biased, truth, got, uncorrected = _virtual_sensors_of_a_biased(model, "yaw_rate", 0.005, drive[0], test)
    assert _rmse(uncorrected - truth) > 0.01
    assert _rmse(got - truth) < 0.7 * _rmse(uncorrected - truth)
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
    assert d["version"] == 6
    back = VehicleIdentifier.from_dict(d)
    assert back.virtual_sensor_var_ == model.virtual_sensor_var_ and back.corrections_ == model.corrections_
    old = VehicleIdentifier.from_dict(model.to_dict())
    old_d = old.to_dict()
    old_d["version"] = 3
    del old_d["params"]["observer"], old_d["params"]["mirror"], old_d["params"]["estimation"]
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
    del old_d["params"]["observer"], old_d["params"]["mirror"], old_d["params"]["estimation"]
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


def test_the_mlp_baseline_is_corrected_alike_from_its_own_error_variances(drive):
    """Like for like: the MLP's virtual sensors get the same corrections, its priors its own networks' errors on the
    training rows; ``observer=False`` runs it uncorrected."""
    pytest.importorskip("sklearn")
    from online_lmn.baselines import MLPIdentifier
    train, test = drive
    mlp = MLPIdentifier("extended", max_iter=200, n_seeds=1).fit(train)
    fixes = mlp.corrections_
    assert sorted(fixes) == ["vx", "yaw_rate"] and fixes["vx"].fed_back and not fixes["yaw_rate"].fed_back
    assert fixes["vx"].prior_var == mlp.virtual_sensor_var_["vx"] > 0
    assert fixes["vx"].process_var == mlp.noise_var_["vx"] > 0 and fixes["vx"].noise_var == mlp.noise_var_["ay"]
    plain = MLPIdentifier("extended", max_iter=200, n_seeds=1, observer=False).fit(train)
    assert plain.corrections_ == {} and "corrected" not in plain.describe()
    assert mlp.describe().endswith("the virtual sensors of vx and yaw_rate corrected by the ay sensor")
    a, b = (m.predict(test, "virtual-sensor") for m in (mlp, plain))
    for o in ("vx", "yaw_rate"):
        assert np.max(np.abs(a[o] - b[o])) > 1e-4, o  # it did correct
    np.testing.assert_array_equal(a["ay"], b["ay"])  # (ay is not corrected)
