import copy
import json
import math
import pickle

import numpy as np
import pytest

import online_lmn
from online_lmn import Flags, ModelFileError, OnlineIdentifier
from online_lmn.baselines import SingleTrackEKF
from online_lmn.flags import OutputEstimate
from online_lmn.narx import term_value
from online_lmn.persistence import online_state_to_dict
from online_lmn.rls import bound_trace, leaf_forgetting, rls_step, rls_update, seed_covariance
from online_lmn.studies import online_virtual_sensor, prequential
from online_lmn.wls import weighted_least_squares


def random_spd(rng, q):
    a = rng.normal(size=(q, q))
    return a @ a.T + q * np.eye(q)


# ---------------------------------------------------------------- the RLS kernel
def test_rls_step_equals_filterpy_kalman_filter(rng):
    """Each leaf's update equals filterpy's KalmanFilter as an RLS: x = theta, F = I, Q = 0, H = x',
    R = lambda_i / Phi_i, fading memory alpha = 1 / sqrt(lambda_i); update, then predict."""
    from filterpy.kalman import KalmanFilter

    q = 6
    theta = rng.normal(size=q)
    p = random_spd(rng, q) * 0.1
    kf = KalmanFilter(dim_x=q, dim_z=1)
    kf.x = theta.copy()[:, None]
    kf.P = p.copy()
    kf.F = np.eye(q)
    kf.Q = np.zeros((q, q))
    true = rng.normal(size=q)
    for _ in range(1000):
        x = np.concatenate([[1.0], rng.normal(size=q - 1)])
        y = x @ true + rng.normal(0, 0.1)
        phi = rng.uniform(0.05, 1.0)
        lam = float(leaf_forgetting(np.array([phi]), 0.98)[0])
        e = y - x @ theta
        t_new, p_new, _ = rls_update(theta[None], p[None], x[None], np.array([e]), np.array([phi]),
                                     np.array([lam]))
        theta, p = t_new[0], p_new[0]
        kf.H = x[None, :]
        kf.R = np.array([[lam / phi]])
        kf.alpha = 1.0 / math.sqrt(lam)
        kf.update(np.array([[y]]))
        kf.predict()
        np.testing.assert_allclose(theta, kf.x.ravel(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(p, kf.P, rtol=1e-9, atol=1e-9 * np.abs(kf.P).max())
    assert np.linalg.norm(theta - true) < 0.1  # and it identified the parameters


def test_a_leaf_without_weight_comes_out_of_the_step_bit_for_bit(rng):
    """rls_step (the learner's numpy path): a leaf at phi = 0 keeps its theta and P exactly, its P is not scaled to
    the trace bound even when over it, and the leaf with weight is updated and bounded."""
    theta = rng.normal(size=(2, 4))
    p = np.stack([random_spd(rng, 4) for _ in range(2)])
    x = rng.normal(size=(2, 4))
    tr = np.einsum("mii->m", p)
    t_new, p_new, finite = rls_step(theta, p, x, np.array([0.7, -0.3]), np.array([0.0, 0.8]), np.array([1.0, 0.99]),
                                    np.array([0.1, 0.1]), 0.5 * tr)
    assert finite is None
    assert np.array_equal(t_new[0], theta[0]) and np.array_equal(p_new[0], p[0])
    assert not np.array_equal(t_new[1], theta[1])
    assert np.isclose(np.trace(p_new[1]), 0.5 * tr[1]) and np.array_equal(p_new[1], p_new[1].T)


def test_online_rls_equals_batch_weighted_least_squares(rng):
    """One kernel, two drivers: RLS without forgetting, started from the WLS of the first rows, ends at the WLS
    of all rows (eq. 4) with the same validity weights."""
    n, q = 600, 4
    r = np.column_stack([np.ones(n), rng.normal(size=(n, q - 1))])
    y = r @ rng.normal(size=q) + rng.normal(0, 0.2, n)
    w = rng.uniform(0.02, 1.0, n)
    theta, info = weighted_least_squares(r[:50], y[:50], w[:50], ridge=0.0)
    p = np.linalg.inv(info)  # r = 1: P is the inverse information matrix
    theta, p = theta[None], p[None]
    for k in range(50, n):
        e = np.array([y[k] - r[k] @ theta[0]])
        theta, p, _ = rls_update(theta, p, r[k][None], e, w[k:k + 1], np.ones(1))
    batch, _ = weighted_least_squares(r, y, w, ridge=0.0)
    np.testing.assert_allclose(theta[0], batch, rtol=1e-9, atol=1e-10)


def test_bound_trace_and_seed_covariance(rng):
    p = np.stack([random_spd(rng, 3) for _ in range(4)])
    tr = np.einsum("mii->m", p)
    bounded = bound_trace(p, tr * np.array([2.0, 0.5, 1.0, 0.1]))
    assert np.allclose(np.einsum("mii->m", bounded), tr * np.array([1.0, 0.5, 1.0, 0.1]))
    info = random_spd(rng, 3)
    s = seed_covariance(info, 0.04, ridge=0.0)
    np.testing.assert_allclose(s, 0.04 * np.linalg.inv(info), rtol=1e-10)
    # a singular information matrix (a direction never excited) still gives a bounded SPD seed
    singular = np.diag([5.0, 2.0, 0.0])
    s2 = seed_covariance(singular, 1.0)
    assert np.all(np.linalg.eigvalsh(s2) > 0) and np.isfinite(s2).all()


# ---------------------------------------------------------------- the identifier
@pytest.fixture(scope="module")
def ident():
    df = online_lmn.load_default_dataset()
    # the learner's machinery on the paper's equation-error fit (fast); the free-run-trained default is exercised
    # by the virtual-sensor tests
    return online_lmn.VehicleIdentifier("extended", training="one-step").fit(df.iloc[:1750])


@pytest.fixture(scope="module")
def test_rows():
    return online_lmn.load_default_dataset().iloc[1750:].reset_index(drop=True)


def _stepped(ident, rows, n):
    """A learner after the first ``n`` rows of ``rows``."""
    online = OnlineIdentifier(ident)
    for r in rows.to_dict("records")[:n]:
        online.step(r)
    return online


def test_frozen_online_run_equals_offline_one_step(ident, test_rows):
    frozen = OnlineIdentifier(ident, learn=False).run(test_rows)
    offline = ident.predict(test_rows, "one-step")
    for c in ("vx", "ay", "yaw_rate"):
        np.testing.assert_allclose(frozen[c][2:], offline[c][2:], rtol=0, atol=1e-12)
    assert (frozen["ay_mode"][:2] == "warmup").all() and (frozen["ay_mode"][2:] == "one-step").all()


def test_seed_covariance_comes_from_the_offline_fit(ident):
    online = OnlineIdentifier(ident)
    k = online.outputs.index("ay")
    info = ident.leaf_information_["ay"][0]
    expected = seed_covariance(info, ident.noise_var_["ay"], online.seed_ridge)
    np.testing.assert_array_equal(online.covariances("ay")[0], expected)
    # the one-step residual variance: at least the sensor noise, at most (2 sigma)^2 on the default data
    assert 0.05 ** 2 <= ident.noise_var_["ay"] <= (2 * 0.05) ** 2
    assert k == 1


def test_covariances_stay_symmetric_positive_definite(ident, test_rows):
    online = OnlineIdentifier(ident, forgetting=0.98)
    online.run(test_rows)
    for out in online.outputs:
        for p in online.covariances(out):
            assert np.array_equal(p, p.T)
            assert np.linalg.eigvalsh(p).min() > 0


def _consistent_operating_point(ident, vx0=20.0):
    """Constant inputs and outputs that the fitted model itself holds stationary: straight ahead at vx0 with the
    slip that keeps vx0 (bisection) and ay, yaw_rate at the model's fixed point. Measurements of the model's own
    steady state carry no error to learn from: whatever the parameters do there is drift."""
    def f(o, vals):
        return ident.networks_[o].predict_one(np.array([term_value(t, lambda s, lag: vals[s])
                                                        for t in ident.specs_[o].terms]))
    vals = {"slip_fl": 0.0, "slip_fr": 0.0, "steer": 0.0, "vx": vx0, "ay": 0.0, "yaw_rate": 0.0}
    for _ in range(30):
        for _ in range(100):
            vals["ay"], vals["yaw_rate"] = f("ay", vals), f("yaw_rate", vals)
        lo, hi = -0.03, 0.03
        for _ in range(60):
            vals["slip_fl"] = vals["slip_fr"] = 0.5 * (lo + hi)
            lo, hi = (lo, vals["slip_fl"]) if f("vx", vals) > vx0 else (vals["slip_fl"], hi)
    for o in ("vx", "ay", "yaw_rate"):
        assert f(o, vals) == pytest.approx(vals[o], abs=1e-9)
        z = ident.networks_[o].transform(np.array([term_value(t, lambda s, lag: vals[s])
                                                   for t in ident.specs_[o].terms]))
        assert np.all((z > 0) & (z < 1))  # inside the training range
    return vals


def _noisy(point, rng):
    inputs = {k: point[k] for k in ("slip_fl", "slip_fr", "steer")}
    return dict(inputs, **{o: point[o] + rng.normal(0, sd) for o, sd in online_lmn.NOISE_STD.items()})


def test_an_hour_without_excitation_changes_nothing(ident):
    """36,000 ticks (an hour) of constant inputs with noisy measurements of the model's own steady state:
    trace(P) bounded, theta unchanged, estimates finite (the default learner: conditional updating)."""
    point = _consistent_operating_point(ident)
    online = OnlineIdentifier(ident)
    theta0, p0 = online.leaves_.theta_.copy(), online.leaves_.P_.copy()
    rng = np.random.default_rng(7)
    for i in range(36_000):
        est = online.step(_noisy(point, rng))
        assert i < 2 or all(math.isfinite(e.value) for e in est.values())
    assert all(e.flags & Flags.NOT_EXCITED for e in est.values())
    assert np.array_equal(online.leaves_.theta_, theta0) and np.array_equal(online.leaves_.P_, p0)
    for o in online.outputs:
        assert abs(est[o].value - point[o]) < 4 * online_lmn.NOISE_STD[o]


def test_windup_bounded_when_learning_without_excitation(ident):
    """The same hour with conditional updating switched off: the validity-weighted forgetting, activity threshold
    and trace bound still keep every P symmetric positive definite with trace(P) under its bound; without the
    bound (and with every leaf updated) the covariance winds up."""
    point = _consistent_operating_point(ident)
    online = OnlineIdentifier(ident, min_excitation=0.0)
    bound = online.trace_factor * online.leaves_.seed_trace_
    rng = np.random.default_rng(8)
    for i in range(36_000):
        est = online.step(_noisy(point, rng))
        assert i < 2 or all(math.isfinite(e.value) for e in est.values())
    assert online.counters_["leaf_updates"] >= 3 * (36_000 - 2)
    tr = np.einsum("mii->m", online.leaves_.P_)
    assert np.all(tr <= bound * (1 + 1e-12)) and tr.max() > 0
    for o in online.outputs:
        for p in online.covariances(o):
            assert np.linalg.eigvalsh(p).min() > 0
        assert np.isfinite(online.network_parameters(o)).all()
        assert abs(est[o].value - point[o]) < 4 * online_lmn.NOISE_STD[o]
    free = OnlineIdentifier(ident, min_excitation=0.0, trace_factor=1e30, activity_threshold=1e-12)
    for i in range(3000):
        free.step(_noisy(point, rng))
    wound_up = np.einsum("mii->m", free.leaves_.P_) / bound  # each leaf's trace against its own bound
    assert wound_up.max() > 10, wound_up


def test_nan_input_holds_estimate_and_skips_update(ident, test_rows):
    online = OnlineIdentifier(ident)
    rows = test_rows.to_dict("records")
    for r in rows[:20]:
        online.step(r)
    theta = online.leaves_.theta_.copy()
    last = {o: online.last_estimate_[k] for k, o in enumerate(online.outputs)}
    bad = dict(rows[20], steer=float("nan"))
    est = online.step(bad)
    for o in ("ay", "yaw_rate"):  # both need steer(k)
        assert est[o].mode == "held" and est[o].flags & Flags.INPUT_INVALID and est[o].flags & Flags.NOT_UPDATED
        assert est[o].value == last[o]
    assert est["vx"].mode == "one-step"  # vx's regressors do not include the steering
    k_vx = online.outputs.index("vx")
    sl = online.stack_.leaf_slices
    assert not np.array_equal(online.leaves_.theta_[sl[k_vx]], theta[sl[k_vx]])  # vx still learned
    for k in (1, 2):
        assert np.array_equal(online.leaves_.theta_[sl[k]], theta[sl[k]])
    assert online.counters_["invalid_inputs"] == 1 and online.counters_["held"] == 2
    # the substituted steering must not count as a measurement in the next ticks either
    est = online.step(rows[21])
    assert est["ay"].mode == "held" and est["ay"].flags & Flags.INPUT_INVALID  # steer(k-1) was invalid
    for k in (22, 23, 24):
        est = online.step(rows[k])
    assert est["ay"].mode == "one-step"
    # a key missing altogether, an inf and a string are bad inputs too
    for bad_value in (None, float("inf"), "x"):
        r = dict(rows[25])
        r["slip_fl"] = bad_value
        online.step(r)
    assert np.isfinite(online.leaves_.theta_).all() and np.isfinite(online.leaves_.P_).all()
    assert np.isfinite(online.lags_.values).all()


def test_a_sample_that_is_not_a_mapping_is_a_type_error_and_changes_nothing(ident, test_rows):
    online = OnlineIdentifier(ident)
    rows = test_rows.to_dict("records")
    for r in rows[:20]:
        online.step(r)
    before = online_state_to_dict(online)
    for call, what in ((lambda b: online.step(b), "step's sample"),
                       (lambda b: online.predict_one(b), "predict_one's x"),
                       (lambda b: online.learn_one(b, rows[20]), "learn_one's x"),
                       (lambda b: online.learn_one(rows[20], b), "learn_one's y")):
        for bad in (None, [0.1, 0.2, 0.3], 5.0):
            with pytest.raises(TypeError, match=f"{what} must be a mapping of signal names to values.*got "
                                                f"{type(bad).__name__}"):
                call(bad)
    assert json.dumps(online_state_to_dict(online), sort_keys=True) == json.dumps(before, sort_keys=True)
    assert online.step(rows[20])["ay"].mode == "one-step"


def test_missing_measurement_is_a_virtual_sensor(ident, test_rows):
    """With learning off, an outage of all measured outputs makes the online identifier run exactly the offline
    simulation mode from the outage on; when measurements return it goes back to one-step."""
    online = OnlineIdentifier(ident, learn=False)
    rows = test_rows.to_dict("records")
    k0, k1 = 100, 160
    ests = []
    for i, r in enumerate(rows[:k1 + 5]):
        if k0 <= i < k1:
            r = {k: v for k, v in r.items() if k not in ("vx", "ay", "yaw_rate")}
        ests.append(online.step(r))
    sim = ident.predict(test_rows.iloc[k0 - ident.max_lag_:k1].reset_index(drop=True), "simulation")
    for o in online.outputs:
        got = np.array([e[o].value for e in ests[k0:k1]])
        np.testing.assert_allclose(got, sim[o].to_numpy()[ident.max_lag_:], rtol=0, atol=1e-12)
        assert all(e[o].mode == "virtual-sensor" for e in ests[k0:k1])
        assert ests[k0][o].flags & Flags.OUTPUT_MISSING
        assert ests[k0 + 1][o].flags & Flags.VIRTUAL
        assert ests[k1][o].mode == "virtual-sensor"  # lag regressors still virtual
        assert ests[k1 + ident.max_lag_][o].mode == "one-step"
    assert online.counters_["missing_outputs"] == 3 * (k1 - k0)


def test_missing_single_output_does_not_update_that_network(ident, test_rows):
    online = OnlineIdentifier(ident)
    rows = test_rows.to_dict("records")
    for r in rows[:10]:
        online.step(r)
    before = online.network_parameters("ay")
    est = online.step(dict(rows[10], ay=float("nan")))
    assert est["ay"].mode == "virtual-sensor" and est["ay"].flags & Flags.NOT_UPDATED
    assert math.isnan(est["ay"].innovation)
    assert np.array_equal(online.network_parameters("ay"), before)
    assert est["vx"].mode == "one-step"


def test_predict_one_does_not_change_state_and_learn_one_equals_step(ident, test_rows):
    rows = test_rows.to_dict("records")
    a, b = OnlineIdentifier(ident), OnlineIdentifier(ident)
    for r in rows[:50]:
        before = json.dumps(a.to_dict())
        # the whole row: the yaw rate reads the tick's measured ay (a same-tick regressor of the extended preset)
        pred = a.predict_one(r)
        assert json.dumps(a.to_dict()) == before
        est = a.step(r)
        if not math.isnan(pred["ay"]):
            assert pred == {o: e.value for o, e in est.items()}
        b.learn_one({k: r[k] for k in ("slip_fl", "slip_fr", "steer")}, {o: r[o] for o in ("vx", "ay", "yaw_rate")})
    assert np.array_equal(a.leaves_.theta_, b.leaves_.theta_) and np.array_equal(a.leaves_.P_, b.leaves_.P_)
    c = a.clone()
    assert c.get_params() == a.get_params() and c.counters_["ticks"] == 0


def test_a_deep_copy_goes_on_as_the_learner_would(ident, test_rows):
    """The studies run each output's virtual sensor on a copy of a learner. The learner's corrections keep two rows as
    views of one buffer, which copy.deepcopy copied apart, so the copy's corrected virtual sensors (vx's and the yaw
    rate's) drifted from the learner's, by up to 0.015 m/s and 0.0015 rad/s over the default test part."""
    rows = test_rows.to_dict("records")
    blanked = [dict(r, vx=float("nan"), yaw_rate=float("nan")) for r in rows[300:]]
    learner, reference, again = OnlineIdentifier(ident), OnlineIdentifier(ident), OnlineIdentifier(ident)
    for r in rows[:300]:
        for one in (learner, reference, again):
            one.step(r)
    twin = copy.deepcopy(learner)
    assert twin.identifier is not learner.identifier
    assert [twin.step(r) for r in blanked] == [reference.step(r) for r in blanked]
    assert learner.counters_["ticks"] == 300  # what the copy did is its own: the learner goes on as before
    pickled, shallow = pickle.loads(pickle.dumps(learner)), copy.copy(learner)  # (which parted the views too)
    assert shallow.identifier is learner.identifier and shallow.leaves_.theta_ is not learner.leaves_.theta_
    want = [again.step(r) for r in blanked]
    assert [pickled.step(r) for r in blanked] == want and [shallow.step(r) for r in blanked] == want
    assert [learner.step(r) for r in blanked] == want


def test_save_resume_is_bit_identical(ident, test_rows, tmp_path):
    rows = test_rows.to_dict("records")
    whole = OnlineIdentifier(ident, forgetting=0.99)
    ref = [whole.step(r) for r in rows]
    first = OnlineIdentifier(ident, forgetting=0.99)
    got = [first.step(r) for r in rows[:333]]
    path = tmp_path / "state.json"
    first.save(path)
    resumed = OnlineIdentifier.load(path, ident)
    got += [resumed.step(r) for r in rows[333:]]
    assert got == ref  # NamedTuples: value, mode, flags and innovation, bit for bit (NaN innovations aside)
    assert np.array_equal(resumed.leaves_.theta_, whole.leaves_.theta_)
    assert np.array_equal(resumed.leaves_.P_, whole.leaves_.P_)
    assert resumed.counters_ == whole.counters_


def test_corrupt_state_file_gives_clear_error(ident, test_rows, tmp_path):
    online = _stepped(ident, test_rows, 5)
    path = tmp_path / "state.json"
    online.save(path)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ModelFileError, match=r"state\.json: corrupt JSON"):
        OnlineIdentifier.load(path, ident)
    d = json.loads(text)
    d["state"]["P"] = d["state"]["P"][:-3]
    path.write_text(json.dumps(d))
    with pytest.raises(ModelFileError, match=r"state\.json: corrupt online state.*'P' has"):
        OnlineIdentifier.load(path, ident)
    d = json.loads(text)
    d["state"]["theta"][0] = None
    path.write_text(json.dumps(d))
    with pytest.raises(ModelFileError, match="non-finite values in \\['theta'\\]"):
        OnlineIdentifier.load(path, ident)
    ident.save(path)
    with pytest.raises(ModelFileError, match="not an online_lmn.OnlineIdentifier file"):
        OnlineIdentifier.load(path, ident)


def test_atomic_save_leaves_no_partial_file(ident, tmp_path, monkeypatch):
    online = OnlineIdentifier(ident)
    path = tmp_path / "state.json"
    online.save(path)
    good = path.read_text()
    import online_lmn.persistence as pers

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(pers.os, "fsync", boom)
    with pytest.raises(OSError):
        online.save(path)
    assert path.read_text() == good
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_diagnostics(ident, test_rows):
    online = _stepped(ident, test_rows, 100)
    d = online.diagnostics()
    assert d["counters"]["ticks"] == 100
    leaf = max(d["outputs"]["ay"], key=lambda s: s["updates"])
    assert leaf["updates"] > 0 and 0 < leaf["lambda"] < 1
    assert leaf["effective_memory"] == pytest.approx(1 / (1 - leaf["lambda"]))
    assert leaf["trace_P"] <= leaf["trace_bound"] and math.isfinite(leaf["last_innovation"])


def test_drift_online_tracks_the_friction_drop():
    """Issue 3: after the drop online RMSE <= 0.75 x offline for ay and yaw_rate; before, at most 5 % worse. On the
    wet road the learner's virtual sensors beat the offline network's (paper regressors: vx 0.06x, ay 0.92x, yaw rate
    0.77x), and the online baseline's are scored on the same rows by the same protocol."""
    from online_lmn.studies import ACCEPTANCE, drift_study
    study = drift_study("paper")
    r = study["ratios"]
    assert r["after"]["ay"] <= ACCEPTANCE["drift_after"] and r["after"]["yaw_rate"] <= ACCEPTANCE["drift_after"]
    assert all(v <= ACCEPTANCE["drift_before"] for v in r["before"].values()), r["before"]
    drop = study["fit_rows"] + study["drop_row"]  # the learner reset its covariances after the drop, never before
    assert study["resets"]["vx"] and min(r for rs in study["resets"].values() for r in rs) >= drop, study["resets"]
    vs = study["virtual_sensor"]  # on the wet road, the learner's virtual sensors against the offline network's
    assert vs["rows"] > 500 and all(s["n"] == vs["rows"] - 2 for s in vs["scores"]["online"].values())
    assert vs["ratios"]["vx"] < 0.5 and vs["ratios"]["ay"] < 1.0 and vs["ratios"]["yaw_rate"] < 1.0, vs["ratios"]
    # the online baseline on the same rows: the single-track EKF fitted on the LMN's rows, both its sensors working
    # up to the learner's state, then the yaw-rate sensor blanked after the warm-up, as the learner's was
    ekf = vs["single_track_ekf"]
    assert {o: s["n"] for o, s in ekf["scores"].items()} == {o: vs["rows"] - 2 for o in ("ay", "yaw_rate")}
    drive = online_lmn.simulate(study["n_samples"], seed=study["seed"], scenario="drift")
    fit, rest = drive.iloc[:study["fit_rows"]], drive.iloc[study["fit_rows"]:].reset_index(drop=True)
    split = vs["learned_rows"]
    yaw = SingleTrackEKF().fit(fit).run(rest, measured=("ay",), after=split + 2)["yaw_rate"].to_numpy()[split + 2:]
    assert ekf["scores"]["yaw_rate"]["rmse"] == pytest.approx(online_lmn.rmse(rest["yaw_rate"].to_numpy()[split + 2:],
                                                                              yaw), rel=1e-12)
    assert ekf["learner_ratios"]["yaw_rate"] == vs["scores"]["online"]["yaw_rate"]["rmse"] / ekf["scores"]["yaw_rate"][
        "rmse"]


def test_a_virtual_sensor_after_learning_across_the_friction_drop_beats_the_frozen_model():
    """Seeded on the dry road, learning over rows that cross the friction drop, ay's virtual sensor on the wet road
    afterwards (its sensor out from the warm-up on, the other networks still learning) is well below the frozen
    model's: 0.59x on this drive; ``bench/online_virtual_sensor.py`` measures 0.56x over 40 friction-drop drives."""
    df = online_lmn.simulate(1500, seed=0, scenario="drift")
    fit_end, learn_end = 600, 1050
    assert fit_end < df.attrs["drop_index"] < learn_end
    ident = online_lmn.VehicleIdentifier("extended").fit(df.iloc[:fit_end])
    test = df.iloc[learn_end:].reset_index(drop=True)
    lag = ident.max_lag_
    frozen = ident.predict(test, "virtual-sensor")["ay"].to_numpy()
    online = OnlineIdentifier(ident)
    prequential(online, df.iloc[fit_end:learn_end])
    updates = online.counters_["updates"]
    run, counters = online_virtual_sensor(lambda: copy.deepcopy(online), test)
    est = [OutputEstimate(v, m, f, math.nan) for v, m, f in zip(run["ay"], run["ay_mode"], run["ay_flags"])]
    assert all(e.mode == "virtual-sensor" and e.valid for e in est[lag:])
    assert counters["ay"]["updates"] > updates  # the measured outputs' networks went on learning
    y = test["ay"].to_numpy()
    rmse = lambda v: float(np.sqrt(np.mean((np.asarray(v)[lag:] - y[lag:]) ** 2)))  # noqa: E731
    assert rmse([e.value for e in est]) <= 0.75 * rmse(frozen)


def test_global_error_option(ident, test_rows):
    local = OnlineIdentifier(ident, error="local").run(test_rows)
    glob = OnlineIdentifier(ident, error="global").run(test_rows)
    assert not np.allclose(local["ay"][2:], glob["ay"][2:])
    for o in ("vx", "ay", "yaw_rate"):  # both learn; neither is far off the other on this drive
        r_local = online_lmn.rmse(test_rows[o][2:], local[o][2:])
        r_glob = online_lmn.rmse(test_rows[o][2:], glob[o][2:])
        assert r_glob < 1.5 * r_local
    with pytest.raises(online_lmn.ConfigurationError):
        OnlineIdentifier(ident, error="both")


def test_a_state_resumes_only_on_its_own_model(ident, test_rows, tmp_path):
    online = _stepped(ident, test_rows, 20)
    path = tmp_path / "state.json"
    online.save(path)
    d = json.loads(path.read_text())
    assert "identifier" not in d and len(d["model_sha256"]) == 64  # the model's fingerprint, not the model
    other = online_lmn.VehicleIdentifier("paper", training="one-step").fit(
        online_lmn.load_default_dataset().iloc[:1750])
    with pytest.raises(ModelFileError, match=r"state\.json: this online state was learned on another model"):
        OnlineIdentifier.load(path, other)
    with pytest.raises(ModelFileError, match="needs its model"):
        OnlineIdentifier.load(path)
    # a version-1 state (it embedded its model; parameters in natural order, padded) still loads
    v1 = dict(d, version=1, identifier=ident.to_dict())
    st = dict(v1["state"])
    q1 = max(n.n_features for n in ident.networks_.values()) + 1
    theta = np.zeros((online.stack_.n_leaves, q1))
    p = np.zeros((online.stack_.n_leaves, q1, q1))
    for k, o in enumerate(online.outputs):
        sl, qn = online.stack_.leaf_slices[k], ident.networks_[o].n_features + 1
        theta[sl, :qn], p[sl, :qn, :qn] = online.network_parameters(o), online.covariances(o)
    st.update(theta=theta.ravel().tolist(), P=p.ravel().tolist(),
              trace_max=[v * online.trace_factor for v in st.pop("seed_trace")], history_ok=st.pop("history_measured"))
    v1["state"] = st
    path.write_text(json.dumps(v1))
    for resumed in (OnlineIdentifier.load(path), OnlineIdentifier.load(path, ident)):
        np.testing.assert_array_equal(resumed.leaves_.theta_, online.leaves_.theta_)
        assert resumed.counters_ == online.counters_


def test_set_params_acts_at_once_or_refuses(ident, test_rows):
    online = OnlineIdentifier(ident)
    online.set_params(trace_factor=10.0, forgetting=0.99)
    bounds = [leaf["trace_bound"] for o in online.outputs for leaf in online.diagnostics()["outputs"][o]]
    np.testing.assert_allclose(bounds, 10.0 * online.leaves_.seed_trace_)
    online.set_params(seed_ridge=1e-2)  # before any update: re-seeds
    for r in test_rows.to_dict("records")[:30]:
        online.step(r)
    assert online.leaves_.n_updates_.any()
    with pytest.raises(online_lmn.ConfigurationError, match="seed_ridge"):
        online.set_params(seed_ridge=1e-3)
    with pytest.raises(online_lmn.ConfigurationError, match="forgetting"):
        online.set_params(forgetting=1.5)
    assert online.forgetting == 0.99  # a refused change leaves the learner as it was


def test_new_drive_forgets_the_lags_and_keeps_what_was_learned(ident, test_rows):
    """After new_drive() a frozen learner estimates the next drive exactly as the offline network does on that
    drive alone (warm-up first, no lag from the last drive); a learning one keeps its parameters."""
    a, b = test_rows.iloc[:300].reset_index(drop=True), test_rows.iloc[300:].reset_index(drop=True)
    frozen = OnlineIdentifier(ident, learn=False)
    frozen.run(a)
    frozen.new_drive()
    second = frozen.run(b)
    offline = ident.predict(b, "one-step")
    lag = ident.max_lag_
    assert (second["ay_mode"][:lag] == "warmup").all()
    for c in ("vx", "ay", "yaw_rate"):
        np.testing.assert_allclose(second[c][lag:], offline[c][lag:], rtol=0, atol=1e-12)
    learner = OnlineIdentifier(ident)
    learner.run(a)
    theta = learner.leaves_.theta_.copy()
    learner.new_drive()
    np.testing.assert_array_equal(learner.leaves_.theta_, theta)
    assert learner.lags_.filled == 0


def test_a_sample_whose_time_does_not_follow_starts_a_new_drive(ident, test_rows, tmp_path):
    """Rows fed one by one (``step(row)`` over a table, the API's way) carry their time, which the learner ignored:
    rows missing in between, or two drives one after the other, were read as consecutive ticks and the lags reached
    across (as a CAN log with a dropout was before the service marked gaps). A sample more than 1.5 ticks after the
    last, or not after it, now starts a new drive (counted in ``gaps``), which estimates exactly as new_drive() does;
    one within half a tick (100 Hz data) is an error that changes nothing. A saved state keeps the last time."""
    rows = test_rows.to_dict("records")
    a, b = rows[:100], rows[130:200]  # 30 rows missing in between
    glued = OnlineIdentifier(ident, learn=False)
    out = [glued.step(r) for r in a + b]
    assert glued.counters_["gaps"] == 1
    told = OnlineIdentifier(ident, learn=False)
    for r in a:
        told.step(r)
    told.new_drive()
    expected = [told.step(r) for r in b]
    assert [e["ay"].mode for e in out[100:]] == [e["ay"].mode for e in expected]
    assert out[100]["ay"].mode == "warmup"
    for e, f in zip(out[100 + ident.max_lag_:], expected[ident.max_lag_:]):
        assert e["ay"].value == f["ay"].value and e["vx"].value == f["vx"].value
    again = OnlineIdentifier(ident, learn=False)  # time going back: the drive replayed after itself
    for r in a + a:
        again.step(r)
    assert again.counters_["gaps"] == 1
    learner = OnlineIdentifier(ident)
    for r in a[:50]:
        learner.step(r)
    before = online_state_to_dict(learner)
    with pytest.raises(online_lmn.DataValidationError, match="comes 0.01 s after the last sample's: the model runs "
                                                             "at 10 Hz"):
        learner.step(dict(a[50], t=a[49]["t"] + 0.01))
    assert json.dumps(online_state_to_dict(learner), sort_keys=True) == json.dumps(before, sort_keys=True)
    learner.step(a[50])  # and goes on
    # a saved state knows its last sample's time: resumed on the next drive's table (t from 0 again), that drive
    # starts afresh rather than reading the last drive's lags
    learner.save(tmp_path / "state.json")
    resumed = OnlineIdentifier.load(tmp_path / "state.json", ident)
    assert resumed.last_t_ == a[50]["t"] and resumed.counters_["gaps"] == learner.counters_["gaps"]
    nxt = dict(b[0], t=0.0)
    assert resumed.step(nxt)["ay"].mode == "warmup" and resumed.counters_["gaps"] == learner.counters_["gaps"] + 1
    assert learner.step(dict(a[51]))["ay"].mode == "one-step"  # (the saved one, stepped on in time, goes on)
    untimed = OnlineIdentifier(ident, learn=False)  # samples without t: nothing to check
    for r in a + b:
        untimed.step({k: v for k, v in r.items() if k != "t"})
    assert untimed.counters_["gaps"] == 0


def test_the_error_can_be_changed_between_ticks(ident, test_rows):
    rows = test_rows.to_dict("records")
    kept, switched = OnlineIdentifier(ident, error="local"), OnlineIdentifier(ident, error="local")
    for r in rows[:30]:
        kept.step(r), switched.step(r)
    switched.set_params(error="global")
    a = [kept.step(r)["ay"].value for r in rows[30:60]]
    b = [switched.step(r)["ay"].value for r in rows[30:60]]
    assert a[0] == b[0] and not np.allclose(a, b)  # the new rule learns from the tick it is set before on
