"""The single-track baseline: exact discretisation, parameter recovery, persistence, modes."""

import numpy as np
import pytest

import online_lmn
from online_lmn import ConfigurationError, ModelFileError, NotFittedError
from online_lmn.baselines import SingleTrack
from online_lmn.singletrack import PARAMETERS, _simulate, continuous_matrices, expm_batch, zoh_exponential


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
    exact = SingleTrack().fit(clean.iloc[:1750])
    for k, v in true.items():  # without noise: to the optimiser's tolerance
        assert exact.params_[k] == pytest.approx(v, rel=1e-4), (k, exact.params_)
    st = SingleTrack().fit(df.iloc[:1750])
    for k, v in true.items():  # with the sensor noise of the default data: within a few per cent
        assert st.params_[k] == pytest.approx(v, rel=0.06), (k, st.params_)
    s = st.score(df.iloc[1750:])
    assert s["ay"]["rmse"] < 1.2 * 0.05 and s["yaw_rate"]["rmse"] < 1.2 * 0.002  # the noise floor


def test_save_load_and_modes(linear_drive, tmp_path):
    df, _ = linear_drive
    st = SingleTrack(max_nfev=50).fit(df.iloc[:600])
    p = tmp_path / "st.json"
    st.save(p)
    back = SingleTrack.load(p)
    assert back.params_ == st.params_ and back.get_params() == st.get_params()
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
