import numpy as np
import pytest

import online_lmn
from online_lmn import ConfigurationError, simulate
from online_lmn.simulator import NOISE_STD


def test_same_seed_same_data_other_seed_other_data():
    a = simulate(300, seed=3, scenario="limit")
    b = simulate(300, seed=3, scenario="limit")
    c = simulate(300, seed=4, scenario="limit")
    assert a.equals(b)
    assert not np.allclose(a["steer"], c["steer"])


def test_schema_and_noise_metadata():
    df = simulate(200, seed=1)
    online_lmn.validate_drive(df)
    assert df.attrs["noise_std"] == NOISE_STD
    assert np.allclose(np.diff(df["t"]), 0.1)


def test_iso_8855_signs_left_turn_is_positive():
    from online_lmn.simulator import SCENARIOS
    df = simulate(600, seed=2, scenario="limit", noise=False)
    steady = df.iloc[20:]
    # in a steady left turn (positive road-wheel angle) yaw rate and lateral acceleration are positive
    left = steady[steady["steer"] > 0.02]
    right = steady[steady["steer"] < -0.02]
    assert len(left) > 20 and len(right) > 20
    assert (left["yaw_rate"] > 0).mean() > 0.9 and (left["ay"] > 0).mean() > 0.9
    assert (right["yaw_rate"] < 0).mean() > 0.9 and (right["ay"] < 0).mean() > 0.9
    # kinematics: ay is about vx * r in quasi-steady cornering
    ratio = (steady["ay"] / (steady["vx"] * steady["yaw_rate"]))[steady["yaw_rate"].abs() > 0.1]
    assert 0.8 < ratio.median() < 1.2
    assert "drift" in SCENARIOS


def test_limit_scenario_reaches_tyre_saturation():
    df = simulate(1500, seed=0, scenario="limit", noise=False)
    assert df["ay"].abs().max() > 0.85 * 9.81  # close to mu g with mu = 1


def test_drift_scenario_drops_friction():
    df = simulate(400, seed=0, scenario="drift")
    k = df.attrs["drop_index"]
    assert df["mu"].iloc[0] == 1.0 and df["mu"].iloc[-1] == pytest.approx(0.45)
    assert df["mu"].iloc[k - 1] == 1.0


def test_drift_drives_do_not_spin():
    """In revision 1 of the simulator the rear-wheel-drive car spun on the wet road in these drives (vx < 0: a
    drive our own schema refuses). Now the driver slows for curves and the car's stability control acts."""
    for vehicle, seed in (("rwd", 0), ("rwd", 9)):
        df = simulate(2500, seed=seed, scenario="drift", params=vehicle)
        assert df["vx"].min() > 10.0, (vehicle, seed, df["vx"].min())
        assert df["ay"].abs().iloc[1300:].max() < 0.9 * 9.81 * df["mu"].iloc[-1] + 0.5  # within the wet grip


def test_unknown_scenario():
    with pytest.raises(ConfigurationError, match="unknown scenario"):
        simulate(10, scenario="snow")


@pytest.mark.parametrize("kwargs, message", [
    ({"seed": -3}, "seed must be a whole number >= 0, got -3"),  # was numpy's 'expected non-negative integer'
    ({"seed": 1.5}, "seed must be a whole number >= 0, got 1.5"),  # was the drive of seed 1
    ({"n_samples": 2.5}, "n_samples must be a whole number of at least 1, got 2.5"),  # was 2 rows
    ({"n_samples": 0}, "n_samples must be a whole number of at least 1, got 0"),
])
def test_a_bad_seed_or_length_is_a_clear_error(kwargs, message, capsys, tmp_path):
    from online_lmn.cli import main
    from online_lmn.simulator import vehicle_variant
    with pytest.raises(ConfigurationError, match=message):
        simulate(**({"n_samples": 10} | kwargs))
    if "seed" in kwargs:
        with pytest.raises(ConfigurationError, match=message):
            vehicle_variant("v70", seed=kwargs["seed"])
    assert len(simulate(10, seed=np.int64(3))) == 10  # numpy's integers are whole numbers too
    assert main(["simulate", "-n", "20", "--seed", "-3", "-o", str(tmp_path / "d.csv")]) == 2
    assert "error: seed must be a whole number >= 0, got -3" in capsys.readouterr().err


def test_default_dataset_is_the_documented_simulation(default_df):
    assert len(default_df) == 2500
    fresh = simulate(2500, seed=0, scenario="default")
    for c in ["t", "slip_fl", "slip_fr", "steer", "vx", "ay", "yaw_rate"]:
        np.testing.assert_allclose(default_df[c], fresh[c], rtol=0, atol=1e-12)
