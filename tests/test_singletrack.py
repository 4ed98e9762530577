"""The single-track baseline: exact discretisation, parameter recovery, persistence, modes."""

import numpy as np
import pytest

import online_lmn
from online_lmn import ConfigurationError, ModelFileError, NotFittedError
from online_lmn.baselines import SingleTrack
from online_lmn.singletrack import PARAMETERS, _simulate, expm_batch


def test_batched_matrix_exponential_equals_scipy(rng):
    from scipy.linalg import expm
    m = rng.normal(size=(200, 3, 3)) * rng.uniform(0.01, 3.0, (200, 1, 1))
    got = expm_batch(m)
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
