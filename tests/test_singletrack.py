"""The single-track baseline: exact discretisation, parameter recovery, zero errors, the prior, persistence,
modes."""

import numpy as np
import pytest

import online_lmn
from online_lmn import ConfigurationError, ModelFileError, NotFittedError
from online_lmn.baselines import SingleTrack
from online_lmn.singletrack import INITIAL, PARAMETERS, _simulate, continuous_matrices, expm_batch, zoh_exponential


def test_batched_matrix_exponential_equals_scipy(rng):
    from scipy.linalg import expm
    m = rng.normal(size=(200, 3, 3)) * rng.uniform(0.01, 3.0, (200, 1, 1))
    got = expm_batch(m)
    want = np.stack([expm(a) for a in m])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_closed_form_discretisation_equals_scipy(rng):
    """The closed form over the parameters' and speeds' whole range: understeering and oversteering cars, complex
    and real poles, through an oversteering car's critical speed (``det A = 0``, the fallback's rows), a standstill
    (the 1 m/s floor) and any augmented 2x2 system at all."""
    from scipy.linalg import expm
    base = np.array([60.0, 60.0, 1.2, 1.5, 0.6, 1.0])
    mats = [continuous_matrices(base * rng.uniform(0.25, 4.0, 6), rng.uniform(0.0, 90.0, 8)) for _ in range(300)]
    oversteer = np.array([60.0, 60.0, 1.5, 1.2, 0.6, 1.0])  # a cf > b cr: critical speed sqrt(cf cr L^2 / 18) = 38 m/s
    mats.append(continuous_matrices(oversteer, np.linspace(30.0, 50.0, 2001)))
    generic = rng.normal(size=(500, 3, 3)) * rng.uniform(0.01, 30.0, (500, 1, 1))
    generic[:, 2, :] = 0.0
    singular = np.array([[[-1.0, 2.0, 0.3], [-0.5, 1.0, 0.2], [0, 0, 0]], [[0, 0, 1.0], [0, 0, 0.5], [0, 0, 0]]])
    m = np.concatenate(mats + [generic / 10.0, singular * 10.0]) * 0.1  # det A = 0 exactly: 0 / 0 without the series
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    assert (np.abs(det) <= 1e-2).sum() > 10  # some rows do take the Taylor series
    got = zoh_exponential(m)
    want = np.stack([expm(a) for a in m])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def linear_drive():
    """A drive whose ay and yaw rate come from a linear single-track model with known parameters (the speed and
    steering of a simulated tyre-saturation drive, whose speed varies enough to separate the 1/vx terms)."""
    base = online_lmn.simulate(2500, seed=5, scenario="limit")
    true = {"cf": 70.0, "cr": 90.0, "a": 1.10, "b": 1.66, "kappa": 1700 / 2900, "g": 1.0}
    ay, r = _simulate(np.array([true[k] for k in PARAMETERS]), base["vx"].to_numpy(), base["steer"].to_numpy(), 0.0,
                      0.1)
    noise = np.random.default_rng(3)
    df = base.copy()
    df["ay"] = ay + noise.normal(0, 0.05, len(df))
    df["yaw_rate"] = r + noise.normal(0, 0.002, len(df))
    return df, true


def test_fit_recovers_known_parameters(linear_drive):
    df, true = linear_drive
    clean = df.copy()
    clean["ay"], clean["yaw_rate"] = _simulate(np.array([true[k] for k in PARAMETERS]), df["vx"].to_numpy(),
                                               df["steer"].to_numpy(), 0.0, 0.1)
    exact = SingleTrack(prior_std=None).fit(clean.iloc[:1750])
    for k, v in true.items():  # the pure output-error fit without noise: to the optimiser's tolerance
        assert exact.params_[k] == pytest.approx(v, rel=1e-4), (k, exact.params_)
    st = SingleTrack().fit(df.iloc[:1750])
    for k, v in true.items():  # the default (its weak prior) with the sensor noise of the default data: a few %
        assert st.params_[k] == pytest.approx(v, rel=0.06), (k, st.params_)
    s = st.score(df.iloc[1750:])
    assert s["ay"]["rmse"] < 1.2 * 0.05 and s["yaw_rate"]["rmse"] < 1.2 * 0.002  # the noise floor


ZERO_ERRORS = {"ay": 0.12, "yaw_rate": -0.006, "steer": 0.004}  # the size of the RAV4 log's (bench/virtual_sensor.py)


def _with_zero_errors(df, true, zero, noise_rng=None):
    """The linear model's drive as sensors with zero errors ``zero`` read it: the tyres see ``steer - d0``, ay and
    the yaw rate read ``+ ay0``, ``+ r0``."""
    out = df.copy()
    ay, r = _simulate(np.array([true[k] for k in PARAMETERS]), df["vx"].to_numpy(),
                      df["steer"].to_numpy() - zero["steer"], 0.0, 0.1)
    out["ay"], out["yaw_rate"] = ay + zero["ay"], r + zero["yaw_rate"]
    if noise_rng is not None:
        out["ay"] += noise_rng.normal(0, 0.05, len(df))
        out["yaw_rate"] += noise_rng.normal(0, 0.002, len(df))
    return out


def test_fit_recovers_a_steering_offset(linear_drive):
    """A steering offset alone (the sensors read true): fitted with the six parameters, all recovered exactly
    without noise by the pure output-error fit; the sensors' zeros are found to be none."""
    df, true = linear_drive
    steered = _with_zero_errors(df, true, dict(ZERO_ERRORS, ay=0.0, yaw_rate=0.0))
    exact = SingleTrack(prior_std=None).fit(steered.iloc[:1750])
    for k, v in true.items():
        assert exact.params_[k] == pytest.approx(v, rel=1e-4), (k, exact.params_)
    assert exact.offsets_ == {"ay": 0.0, "yaw_rate": 0.0, "steer": pytest.approx(ZERO_ERRORS["steer"], abs=1e-7)}
    assert exact.fit_report_["sensor_zeros_fitted"] is False


def test_fit_allows_for_the_sensors_zero_errors(linear_drive):
    """With zero errors on all three sensors and the default data's noise, ay and the yaw rate disagree, so the fit
    fits the sensors' zeros too and finds them; its virtual sensors stay near the noise, where the six parameters
    alone miss by the zero errors and more."""
    df, true = linear_drive
    noisy = _with_zero_errors(df, true, ZERO_ERRORS, np.random.default_rng(3))
    st = SingleTrack().fit(noisy.iloc[:1750])
    assert st.fit_report_["sensor_zeros_fitted"] is True
    assert st.offsets_["ay"] == pytest.approx(ZERO_ERRORS["ay"], abs=0.025), st.offsets_
    assert st.offsets_["yaw_rate"] == pytest.approx(ZERO_ERRORS["yaw_rate"], abs=0.001), st.offsets_
    assert st.offsets_["steer"] == pytest.approx(ZERO_ERRORS["steer"], abs=0.001), st.offsets_
    s = st.score(noisy.iloc[1750:])
    assert s["ay"]["rmse"] < 1.3 * 0.05 and s["yaw_rate"]["rmse"] < 1.3 * 0.002  # near the noise floor
    six = SingleTrack(offsets=False).fit(noisy.iloc[:1750])
    assert six.offsets_ == {"ay": 0.0, "yaw_rate": 0.0, "steer": 0.0}
    s6 = six.score(noisy.iloc[1750:])
    assert s6["ay"]["rmse"] > 1.5 * s["ay"]["rmse"] and s6["yaw_rate"]["rmse"] > 1.5 * s["yaw_rate"]["rmse"]


def test_a_weak_prior_pins_what_a_drive_cannot_tell_apart():
    """On a straight, gentle drive the steering shows the steady-state gains and little else: the pure
    output-error fit leaves the axle distances wherever its valley took it, the default's weak prior keeps them near
    the start, at the same error of the estimates."""
    df = online_lmn.simulate(1200, seed=2, scenario="highway")
    free, pinned = SingleTrack(prior_std=None).fit(df.iloc[:840]), SingleTrack().fit(df.iloc[:840])
    drift = max(abs(np.log(free.params_[k] / INITIAL[k])) for k in ("a", "b"))
    held = max(abs(np.log(pinned.params_[k] / INITIAL[k])) for k in ("a", "b"))
    assert held < 1.0 < drift, (free.params_, pinned.params_)
    sf, sp = free.score(df.iloc[840:]), pinned.score(df.iloc[840:])
    for o in ("ay", "yaw_rate"):
        assert sp[o]["rmse"] < 1.1 * sf[o]["rmse"], (o, sf[o], sp[o])
    with pytest.raises(ConfigurationError, match="prior_std"):
        SingleTrack(prior_std=0.0).fit(df)
    with pytest.raises(ConfigurationError, match="offsets"):
        SingleTrack(offsets="yes").fit(df)


def test_save_load_and_modes(linear_drive, tmp_path):
    df, _ = linear_drive
    st = SingleTrack(max_nfev=50).fit(df.iloc[:600])
    p = tmp_path / "st.json"
    st.save(p)
    back = SingleTrack.load(p)
    assert back.params_ == st.params_ and back.offsets_ == st.offsets_ and back.get_params() == st.get_params()
    assert back.predict(df.iloc[600:900]).equals(st.predict(df.iloc[600:900]))
    assert st.predict(df, "simulation").equals(st.predict(df, "virtual-sensor"))  # it never reads ay or yaw rate
    with pytest.raises(ConfigurationError, match="runs free only"):
        st.predict(df, "one-step")
    with pytest.raises(NotFittedError):
        SingleTrack().predict(df)
    with pytest.raises(ConfigurationError, match="positive"):
        SingleTrack(initial={"cf": -1.0}).fit(df)
    d = st.to_dict()
    d["parameters"]["kappa"] = -2.0
    with pytest.raises(ModelFileError, match="positive"):
        SingleTrack.from_dict(d, source="st.json")
    d = st.to_dict()
    d["offsets"]["steer"] = float("inf")
    with pytest.raises(ModelFileError, match="offsets"):
        SingleTrack.from_dict(d, source="st.json")
    old = st.to_dict()  # version 1: six parameters, no zero errors
    old["version"] = 1
    del old["offsets"], old["params"]["offsets"], old["params"]["prior_std"]
    v1 = SingleTrack.from_dict(old)
    assert v1.offsets is False and v1.prior_std is None and v1.offsets_ == {"ay": 0.0, "yaw_rate": 0.0, "steer": 0.0}
