"""The single-track EKF: it tracks a stiffness change, estimates a missing output from the other, and keeps its
state through bad input and a file."""

import math

import numpy as np
import pytest

import online_lmn
from online_lmn import ModelFileError
from online_lmn.baselines import SingleTrack, SingleTrackEKF
from online_lmn.singletrack import PARAMETERS
from online_lmn.singletrack_ekf import FACTOR_LIMIT, Q_SCALES

TRUE = {"cf": 70.0, "cr": 90.0, "a": 1.10, "b": 1.66, "kappa": 1700 / 2900, "g": 1.0}
DROP, FACTOR = 1250, 0.6
NOISE = {"ay": 0.05, "yaw_rate": 0.002}


def _rk4_single_track(vx, steer, factor, substeps=20, ts=0.1):
    """ay and r of the linear single-track model with cornering stiffnesses ``factor[k]`` times TRUE's, integrated
    by RK4 on ``substeps`` per sample (independent of the filter's matrix exponential)."""
    cf0, cr0, a, b, kappa, g = (TRUE[k] for k in PARAMETERS)
    h = ts / substeps

    def f(vy, r, v, d, cf, cr):
        af, ar = g * d - (vy + a * r) / v, -(vy - b * r) / v
        return cf * af + cr * ar - v * r, kappa * (a * cf * af - b * cr * ar)

    vy = r = 0.0
    ay_out, r_out = np.empty(len(vx)), np.empty(len(vx))
    for k in range(len(vx)):
        u = v, d, cf, cr = max(vx[k], 1.0), steer[k], cf0 * factor[k], cr0 * factor[k]
        ay_out[k] = cf * (g * d - (vy + a * r) / v) - cr * (vy - b * r) / v
        r_out[k] = r
        for _ in range(substeps):
            k1 = f(vy, r, *u)
            k2 = f(vy + h / 2 * k1[0], r + h / 2 * k1[1], *u)
            k3 = f(vy + h / 2 * k2[0], r + h / 2 * k2[1], *u)
            k4 = f(vy + h * k3[0], r + h * k3[1], *u)
            vy += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            r += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return ay_out, r_out


@pytest.fixture(scope="module")
def stiffness_drop():
    """A linear single-track drive (the speed and steering of a simulated limit drive) whose cornering stiffness
    drops to 0.6 of its value at row 1250, as on a wet road."""
    base = online_lmn.simulate(2500, seed=5, scenario="limit")
    factor = np.where(np.arange(len(base)) < DROP, 1.0, FACTOR)
    ay, r = _rk4_single_track(base["vx"].to_numpy(), base["steer"].to_numpy(), factor)
    noise = np.random.default_rng(11)
    df = base.copy()
    df["ay"] = ay + noise.normal(0, NOISE["ay"], len(df))
    df["yaw_rate"] = r + noise.normal(0, NOISE["yaw_rate"], len(df))
    return df


def _true_model() -> SingleTrack:
    st = SingleTrack()
    st.params_ = dict(TRUE)
    return st


def test_the_filter_tracks_a_stiffness_drop(stiffness_drop):
    """With both sensors and the steering gain held, the stiffness factor is 1 before the drop and 0.6 after it."""
    ekf = SingleTrackEKF(q_gain=0.0, r_ay=NOISE["ay"], r_yaw=NOISE["yaw_rate"]).seed(_true_model())
    run = ekf.run(stiffness_drop)
    s = run["stiffness"].to_numpy()
    assert np.median(s[300:DROP]) == pytest.approx(1.0, abs=0.03)
    assert np.median(s[DROP + 250:]) == pytest.approx(FACTOR, abs=0.04)
    assert np.abs(run["steer_gain"] - 1.0).max() < 0.03  # no random walk: only its initial uncertainty moves it
    assert set(ekf.counts_.values()) == {0}  # run leaves the filter as it was


def test_its_virtual_sensors_follow_the_drop_where_the_offline_model_cannot(stiffness_drop):
    """Fitted on the dry part alone, the offline model keeps the dry stiffness; the filter's virtual sensors (each
    output from the other, default settings) follow the wet road. (Measured: ay 0.28 and the yaw rate 0.23 of the
    frozen model's RMSE, about 3 sigma each; from one sensor the filter cannot tell the stiffness from the steering
    gain and offset well, so it gets their joint effect right rather than each.)"""
    train, test = stiffness_drop.iloc[:1000], stiffness_drop.iloc[DROP + 50:]
    st = SingleTrack().fit(train)
    ekf = SingleTrackEKF().seed(st, train)
    frozen, online = st.score(test), ekf.score(test)
    assert online["ay"]["rmse"] < 0.4 * frozen["ay"]["rmse"], (online["ay"], frozen["ay"])
    assert online["yaw_rate"]["rmse"] < 0.4 * frozen["yaw_rate"]["rmse"], (online["yaw_rate"], frozen["yaw_rate"])


def test_virtual_sensor_mode_is_the_filter_run_with_that_sensor_out(stiffness_drop):
    df = stiffness_drop.iloc[:400]
    ekf = SingleTrackEKF().fit(df)
    pred = ekf.predict(df, "virtual-sensor")
    for out, other in (("ay", "yaw_rate"), ("yaw_rate", "ay")):
        ekf.reset(float(df["yaw_rate"].iloc[0]))
        manual = [ekf.step({"steer": row.steer, "vx": row.vx, other: getattr(row, other),
                            **({out: getattr(row, out)} if k < ekf.warmup else {})})[out]
                  for k, row in enumerate(df.itertuples())]
        np.testing.assert_array_equal(pred[out].to_numpy(), manual)
    assert ekf.predict(df, "simulation")["ay"].notna().all()
    with pytest.raises(online_lmn.ConfigurationError, match="without its sensor"):
        ekf.predict(df, "one-step")


def _state(ekf):
    st = ekf.get_state()
    return np.array(st["x"]), np.array(st["P"])


def test_bad_input_is_counted_and_changes_nothing(stiffness_drop):
    df = stiffness_drop.iloc[:200]
    ekf = SingleTrackEKF().fit(df)
    for row in df.iloc[:50].itertuples():
        ekf.step({"steer": row.steer, "vx": row.vx, "ay": row.ay, "yaw_rate": row.yaw_rate})
    x, p = _state(ekf)
    out = ekf.step({"steer": math.nan, "vx": 20.0, "ay": 1.0, "yaw_rate": 0.1})
    assert math.isnan(out["ay"]) and math.isnan(out["yaw_rate"]) and ekf.counts_["bad_inputs"] == 1
    out = ekf.step({"vx": 20.0, "ay": 1.0})  # no steering at all
    assert math.isnan(out["yaw_rate"]) and ekf.counts_["bad_inputs"] == 2
    out = ekf.step({"steer": None, "vx": "fast", "ay": 1.0})
    assert math.isnan(out["ay"]) and ekf.counts_["bad_inputs"] == 3
    x2, p2 = _state(ekf)
    np.testing.assert_array_equal(x, x2)
    np.testing.assert_array_equal(p, p2)
    # a NaN measurement is a sensor out: the same as leaving the key away
    twin, twin2 = SingleTrackEKF.from_dict(ekf.to_dict()), SingleTrackEKF.from_dict(ekf.to_dict())
    a = ekf.step({"steer": 0.01, "vx": 20.0, "ay": 0.4, "yaw_rate": math.nan})
    b = twin.step({"steer": 0.01, "vx": 20.0, "ay": 0.4})
    c = twin2.step({"steer": 0.01, "vx": 20.0, "ay": 0.4, "yaw_rate": None})
    assert a == b == c


def test_adversarial_measurements_keep_the_factors_within_their_limits(stiffness_drop):
    ekf = SingleTrackEKF().fit(stiffness_drop.iloc[:300])
    rng = np.random.default_rng(2)
    for k in range(300):
        out = ekf.step({"steer": 0.05 * rng.standard_normal(), "vx": 15.0, "ay": 1e3 * rng.standard_normal(),
                        "yaw_rate": 50.0 * rng.standard_normal()})
        assert math.isfinite(out["ay"]) and math.isfinite(out["yaw_rate"])
        for f in ("stiffness", "steer_gain"):
            assert 1 / FACTOR_LIMIT - 1e-12 <= out[f] <= FACTOR_LIMIT + 1e-12
    assert ekf.counts_["clamped"] > 0


def test_a_saved_filter_continues_where_it_stopped(stiffness_drop, tmp_path):
    df = stiffness_drop.iloc[:300]
    ekf = SingleTrackEKF().fit(df)
    rows = [{"steer": r.steer, "vx": r.vx, "ay": r.ay} for r in df.itertuples()]
    for s in rows[:150]:
        ekf.step(s)
    path = tmp_path / "ekf.json"
    ekf.save(path)
    back = SingleTrackEKF.load(path)
    assert back.get_params() == ekf.get_params() and back.counts_ == ekf.counts_
    assert [back.step(s) for s in rows[150:]] == [ekf.step(s) for s in rows[150:]]
    bad = ekf.to_dict()
    bad["state"]["x"] = [0.0, 0.0, "x"]
    with pytest.raises(ModelFileError, match="corrupt single-track filter"):
        SingleTrackEKF.from_dict(bad, source="f.json")
    bad = ekf.to_dict()
    bad["noise"]["ay"] = -1.0
    with pytest.raises(ModelFileError, match="positive"):
        SingleTrackEKF.from_dict(bad, source="f.json")
    bad = ekf.to_dict()
    bad["state"]["P"][0][0] = math.inf
    with pytest.raises(ModelFileError, match="finite"):
        SingleTrackEKF.from_dict(bad, source="f.json")
    kept = ekf.get_state()
    with pytest.raises(online_lmn.ConfigurationError, match="5x5"):
        ekf.set_state(dict(kept, P=[[1.0]]))
    assert ekf.get_state() == kept


def test_a_standing_car_teaches_the_parameters_nothing(stiffness_drop):
    """At a standstill the model's forces vanish: below min_speed the measurements correct vy and r but leave the
    factors and the offset as they were (without that, steering a still car drove both factors to their lower
    limit)."""
    ekf = SingleTrackEKF().fit(stiffness_drop.iloc[:300])
    rng = np.random.default_rng(4)
    for _ in range(200):
        out = ekf.step({"steer": 0.3 * rng.standard_normal(), "vx": 0.5, "ay": 0.0, "yaw_rate": 0.0})
    assert out["stiffness"] == out["steer_gain"] == 1.0 and out["steer_offset"] == ekf.offsets_["steer"]
    assert ekf.counts_["slow"] == 200 and ekf.counts_["clamped"] == 0
    assert abs(out["yaw_rate"]) < 0.01  # the yaw rate still follows its sensor
    state = ekf.get_state()
    assert np.all(np.linalg.eigvalsh(np.array(state["P"])) > 0)  # the Joseph form keeps P positive definite
    ekf.step({"steer": 0.05, "vx": 20.0, "ay": 3.0})  # moving: it learns again
    assert ekf.factors()["stiffness"] != 1.0


def test_the_process_noise_scale_is_chosen_on_the_training_drive(stiffness_drop, tmp_path):
    """``q_scale="auto"`` picks the scale of the parameters' random walks whose virtual sensors are best on the drive
    it is fitted on, and that choice is what the filter runs with and saves (on this drive, whose stiffness drops
    in the middle, 0.3 of the default's: measured scores 0.029, 0.026, 0.029, 0.030 for 0.1, 0.3, 1, 3)."""
    df = stiffness_drop.iloc[700:1900]
    st = SingleTrack().fit(df)
    ekf = SingleTrackEKF().seed(st, df)
    assert sorted(ekf.q_scale_scores_) == list(Q_SCALES) and ekf.q_scale_ == 0.3
    assert ekf.q_scale_ == min(ekf.q_scale_scores_, key=ekf.q_scale_scores_.get)
    assert ekf.q_scale_scores_[ekf.q_scale_] < min(v for k, v in ekf.q_scale_scores_.items() if k != ekf.q_scale_)
    fixed = SingleTrackEKF(q_scale=ekf.q_scale_).seed(st, df)
    assert fixed.q_scale_scores_ == {}
    s = fixed.score(df)
    assert math.sqrt(s["ay"]["rmse"] * s["yaw_rate"]["rmse"]) == pytest.approx(ekf.q_scale_scores_[ekf.q_scale_])
    assert ekf.to_dict()["state"] == fixed.to_dict()["state"]  # the choice leaves the filter at its start
    path = tmp_path / "ekf.json"
    ekf.save(path)
    back = SingleTrackEKF.load(path)
    assert back.q_scale_ == ekf.q_scale_ and back.q_scale_scores_ == ekf.q_scale_scores_
    assert back.score(df) == ekf.score(df)
    old = ekf.to_dict()  # a version-1 file had no scale: it ran with 1
    old["version"] = 1
    del old["q_scale"], old["q_scale_scores"], old["params"]["q_scale"]
    assert SingleTrackEKF.from_dict(old).q_scale_ == 1.0
    bad = ekf.to_dict()
    bad["q_scale"] = -0.3
    with pytest.raises(ModelFileError, match="q_scale"):
        SingleTrackEKF.from_dict(bad, source="f.json")
    no_drive = SingleTrackEKF(r_ay=0.05, r_yaw=0.002).seed(st)
    assert no_drive.q_scale_ == 1.0 and no_drive.q_scale_scores_ == {}
    with pytest.raises(online_lmn.ConfigurationError, match="q_scale"):
        SingleTrackEKF(q_scale="fast").seed(st, df)
    with pytest.raises(online_lmn.ConfigurationError, match="q_scale"):
        SingleTrackEKF(q_scale=-1.0).seed(st, df)


def test_the_filter_starts_from_the_offline_zero_errors(stiffness_drop, tmp_path):
    """Seeded from a fit with zero errors, the filter reads its sensors less them and starts its steering offset
    from the fit's: on a drive whose sensors read 0.3 m/s^2 and -0.01 rad/s off, its virtual sensors are those of
    the same drive read true; a filter told of no zero errors misses by them. A file of version 2 (before zero
    errors) reads as none."""
    true = stiffness_drop.iloc[:DROP]
    df = true.copy()
    df["ay"] += 0.3
    df["yaw_rate"] -= 0.01
    train, test = df.iloc[:900], df.iloc[900:]
    st = SingleTrack().fit(train)
    assert st.offsets_["ay"] == pytest.approx(0.3, abs=0.01)
    assert st.offsets_["yaw_rate"] == pytest.approx(-0.01, abs=5e-4)
    ekf = SingleTrackEKF(q_scale=1.0).seed(st, train)
    assert ekf.offsets_ == st.offsets_ and ekf.factors()["steer_offset"] == st.offsets_["steer"]
    read_true = SingleTrackEKF(q_scale=1.0).seed(SingleTrack().fit(true.iloc[:900]), true.iloc[:900])
    blind = SingleTrack(offsets=False)
    blind.params_, blind.offsets_ = dict(st.params_), dict.fromkeys(st.offsets_, 0.0)
    told, untold = ekf.score(test), SingleTrackEKF(q_scale=1.0).seed(blind, train).score(test)
    truth = read_true.score(true.iloc[900:])
    for o in ("ay", "yaw_rate"):
        assert told[o]["rmse"] == pytest.approx(truth[o]["rmse"], rel=1e-3), (o, told[o], truth[o])
        assert untold[o]["rmse"] > 5.0 * told[o]["rmse"], (o, told[o], untold[o])
    path = tmp_path / "ekf.json"
    ekf.save(path)
    back = SingleTrackEKF.load(path)
    assert back.offsets_ == ekf.offsets_ and back.score(test) == told
    old = ekf.to_dict()
    old["version"] = 2
    del old["seed_offsets"]
    assert SingleTrackEKF.from_dict(old).offsets_ == {"ay": 0.0, "yaw_rate": 0.0, "steer": 0.0}
    bad = ekf.to_dict()
    bad["seed_offsets"]["ay"] = float("nan")
    with pytest.raises(ModelFileError, match="offsets"):
        SingleTrackEKF.from_dict(bad, source="f.json")
