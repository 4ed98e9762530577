"""Training on the mirror image of a drive (online_lmn.mirror): the image itself, the fit that uses it, and what a
model file says about it."""

import numpy as np
import pandas as pd
import pytest

from online_lmn import VehicleIdentifier
from online_lmn.mirror import IMAGE_MARGIN, ODD_OUTPUTS, keeps_image, mirrored, partners, sensor_zero
from online_lmn.simulator import simulate


@pytest.fixture(scope="module")
def plain(fitted_extended_unmirrored):
    """The default fit without the mirror image."""
    return fitted_extended_unmirrored


@pytest.fixture(scope="module")
def mirror(train_test):
    """The default fit with the mirror image, whatever the hold-out says."""
    return VehicleIdentifier("extended", mirror=True).fit(train_test[0])


def _image(df: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame(mirrored({c: df[c].to_numpy() for c in df.columns}), index=df.index)[list(df.columns)]


def test_the_image_exchanges_left_and_right_and_is_its_own_inverse():
    d = {"t": np.arange(3.0), "slip_fl": np.array([0.01, 0.02, 0.03]), "slip_fr": np.array([0.04, 0.05, 0.06]),
         "steer": np.array([0.1, -0.2, 0.0]), "vx": np.array([10.0, 11.0, 12.0]), "ay": np.array([1.0, -2.0, 3.0]),
         "yaw_rate": np.array([0.1, -0.2, 0.3])}
    m = mirrored(d)
    assert np.array_equal(m["slip_fl"], d["slip_fr"]) and np.array_equal(m["slip_fr"], d["slip_fl"])
    for c in ("steer", "ay", "yaw_rate"):
        assert np.array_equal(m[c], -d[c])
    assert np.array_equal(m["vx"], d["vx"]) and np.array_equal(m["t"], d["t"])
    back = mirrored(m)
    assert all(np.array_equal(back[c], d[c]) for c in d)
    assert d["ay"][1] == -2.0  # the input is left as it was


def test_an_image_about_a_zero_reflects_about_it_and_is_its_own_inverse():
    d = {"steer": np.array([0.1, -0.2]), "ay": np.array([1.0, -2.0]), "yaw_rate": np.array([0.1, -0.2]),
         "vx": np.array([10.0, 11.0])}
    zero = {"ay": 0.1, "yaw_rate": -0.01}
    m = mirrored(d, zero)
    np.testing.assert_allclose(m["ay"], [-0.8, 2.2])
    np.testing.assert_allclose(m["yaw_rate"], [-0.12, 0.18])
    np.testing.assert_array_equal(m["steer"], -d["steer"])  # no steering offset: about zero
    back = mirrored(m, zero)
    assert all(np.allclose(back[c], d[c], rtol=0, atol=1e-15) for c in d)


def _offset(df: pd.DataFrame, a0: float, r0: float) -> dict:
    d = {c: df[c].to_numpy(dtype=float) for c in df.columns}
    d["ay"], d["yaw_rate"] = d["ay"] + a0, d["yaw_rate"] + r0
    return d


@pytest.mark.parametrize("scenario, seed", [("default", 3), ("limit", 8), ("city", 11), ("highway", 4)])
def test_the_zero_of_sensors_that_agree_is_zero_and_an_offset_is_found(scenario, seed):
    """Sensors without an offset (the simulator's) read zero exactly: ``ay - vx * yaw_rate`` averages out, and
    nothing is estimated. With ay and the yaw rate offset (the size of the RAV4 log's), the zero is found to
    within 0.03 m/s^2 and 0.0012 rad/s (0.022 and 0.0009 the largest errors over the 100 development drives of
    seeds 1000-1009; they lie along the line ``a0 = r0 * mean(vx)``, which the mean leaves open), and the mirror
    image about it keeps the drive's offsets instead of changing their sign."""
    df = simulate(1750, seed=seed, scenario=scenario, params="rwd" if seed % 2 else "v70")  # both cars
    assert sensor_zero(_offset(df, 0.0, 0.0)) == {"ay": 0.0, "yaw_rate": 0.0}
    for a0, r0 in ((0.1, -0.006), (-0.1, 0.006)):
        d = _offset(df, a0, r0)
        z = sensor_zero(d)
        assert abs(z["ay"] - a0) < 0.03 and abs(z["yaw_rate"] - r0) < 0.0012, z
        c = np.mean(d["ay"] - d["vx"] * d["yaw_rate"])
        m, flipped = mirrored(d, z), mirrored(d)
        # the image's sensors disagree as the drive's do; about zero, the other way
        assert np.mean(m["ay"] - m["vx"] * m["yaw_rate"]) == pytest.approx(c)
        assert np.mean(flipped["ay"] - flipped["vx"] * flipped["yaw_rate"]) == pytest.approx(-c)


def test_the_zero_of_a_drive_too_short_or_without_the_signals_is_zero():
    assert sensor_zero(_offset(simulate(300, seed=2), 0.5, 0.0)) == {"ay": 0.0, "yaw_rate": 0.0}  # 3 10-s blocks
    d = _offset(simulate(1000, seed=2), 0.5, 0.0)
    del d["steer"]
    assert sensor_zero(d) == {"ay": 0.0, "yaw_rate": 0.0}


def test_without_a_linear_range_the_disagreement_goes_to_ay():
    """A steady circle at 3 m/s^2 (no row in the linear range) with ay reading 0.2 m/s^2 high: the yaw rate's zero
    cannot be found, so it is taken as 0 and ay's as the whole disagreement, which the image then keeps."""
    rng = np.random.default_rng(0)
    n = 1000
    vx = 10.0 + 0.1 * rng.standard_normal(n)
    r = 0.3 + 0.002 * rng.standard_normal(n)
    d = {"vx": vx, "yaw_rate": r, "ay": vx * r + 0.2 + 0.05 * rng.standard_normal(n), "steer": np.full(n, 0.05)}
    z = sensor_zero(d)
    assert z["yaw_rate"] == 0.0 and z["ay"] == pytest.approx(0.2, abs=0.01)


def test_a_gap_in_a_slip_leaves_that_axle_out_of_the_zero():
    d = _offset(simulate(1750, seed=3), 0.1, -0.006)
    d["slip_fl"] = d["slip_fl"].copy()
    d["slip_fl"][100] = np.nan
    z = sensor_zero(d)  # from the steering and the rear slips; the steering alone: within 0.103 and 0.0036
    assert abs(z["ay"] - 0.1) < 0.11 and abs(z["yaw_rate"] + 0.006) < 0.004


def test_a_wheel_without_its_partner_is_named():
    assert partners(("vx", "slip_rl")) == {"slip_rr"}
    assert partners(("slip_fl", "slip_fr", "steer")) == set()
    with pytest.raises(KeyError, match="slip_rr"):
        mirrored({"slip_rl": np.zeros(3), "ay": np.zeros(3)})


def test_the_image_stays_unless_the_drive_alone_does_clearly_better():
    """The car's symmetry is the default: a hold-out error within IMAGE_MARGIN of the drive alone's keeps the image,
    one beyond it does not, and a failed or missing score never decides for the image."""
    assert 0.0 < IMAGE_MARGIN < 0.5
    m = IMAGE_MARGIN
    assert keeps_image(1.0, 0.9) and keeps_image(1.0, 1.0) and keeps_image(1.0, 1.0 + 0.95 * m)
    assert not keeps_image(1.0, 1.0 + 1.05 * m) and not keeps_image(1.0, 2.0)
    assert keeps_image(1.0, 1.04, margin=0.05) and not keeps_image(1.0, 1.0, margin=-0.01)
    assert not keeps_image(1.0, float("nan")) and not keeps_image(float("nan"), float("nan"))
    assert keeps_image(float("nan"), 1.0)  # the drive alone's free run failed: the image is all there is


def test_the_fit_decides_by_keeps_image(monkeypatch):
    """The fit's choice goes through keeps_image with the hold-out scores it reports: forced to keep the image, it
    does so even where the image is far behind (a short limit drive, where the rule itself would not)."""
    import online_lmn.identifier as identifier

    calls = []

    def always(drive_score, image_score):
        calls.append((drive_score, image_score))
        return True

    monkeypatch.setattr(identifier, "keeps_image", always)
    report = VehicleIdentifier("paper").fit(simulate(600, seed=3, scenario="limit")).training_report_
    assert not report["vx"]["mirrored"]
    for o in ODD_OUTPUTS:
        scores = report[o]["holdout_free_run_rmse_by_mirror"]
        assert report[o]["mirrored"] and (scores["drive"], scores["mirrored"]) in calls
        assert not keeps_image(scores["drive"], scores["mirrored"])  # the image is behind: only the patch kept it
    assert len(calls) == len(ODD_OUTPUTS)


def test_auto_keeps_for_each_odd_output_the_image_unless_the_hold_out_says_otherwise(fitted_extended, mirror, plain,
                                                                                     train_test):
    """With free-run training, ``"auto"`` fits ay's and the yaw rate's networks on the drive alone and with its image
    and keeps the one with the image unless its virtual sensor did worse on the measured hold-out by IMAGE_MARGIN or
    more; vx's trains on the drive alone, and one-step training (the paper's method) never mirrors."""
    assert fitted_extended.get_params()["mirror"] == "auto" and fitted_extended.training == "simulation"
    report = fitted_extended.training_report_
    assert not report["vx"]["mirrored"] and "holdout_free_run_rmse_by_mirror" not in report["vx"]
    for o in ODD_OUTPUTS:
        scores = report[o]["holdout_free_run_rmse_by_mirror"]
        assert set(scores) == {"drive", "mirrored"} and all(np.isfinite(v) for v in scores.values())
        assert report[o]["mirrored"] == keeps_image(scores["drive"], scores["mirrored"])
        assert report[o]["mirror_zero"] == [{"ay": 0.0, "yaw_rate": 0.0}]  # the simulator's sensors agree
        kept = mirror if report[o]["mirrored"] else plain  # the same network as the fit that knew its choice
        np.testing.assert_array_equal(fitted_extended.networks_[o].theta, kept.networks_[o].theta)
    assert all(mirror.training_report_[o]["mirrored"] for o in ODD_OUTPUTS)
    assert not any(r["mirrored"] for r in plain.training_report_.values())
    one_step = VehicleIdentifier("extended", training="one-step").fit(train_test[0])
    assert not any(r["mirrored"] for r in one_step.training_report_.values())
    forced = VehicleIdentifier("paper", training="one-step", mirror=True).fit(train_test[0])
    assert forced.training_report_["ay"]["mirrored"] and not forced.training_report_["vx"]["mirrored"]
    assert forced.n_train_ == len(train_test[0]) and forced.n_drives_ == 1  # the image is not counted as data
    # the envelope covers the image: the training range of an odd output is symmetric about zero
    lo, hi = forced.output_range_["ay"]
    assert lo == -hi


@pytest.mark.parametrize("mode", ["one-step", "virtual-sensor"])
def test_a_mirrored_fit_answers_the_mirror_image_of_a_drive_with_the_mirror_image(mirror, plain, train_test, mode):
    """The car is symmetric, and so is a network trained on each drive and its image: driven through the image of
    the test drive, ay's and the yaw rate's estimates are the original ones with the sign changed (to rounding).
    A missed sign or an unswapped wheel anywhere in the image, the partition or the envelope breaks this."""
    test = train_test[1]
    got = mirror.predict(_image(test), mode=mode)
    want = mirror.predict(test, mode=mode)
    for o in ODD_OUTPUTS:
        a, b = got[o].to_numpy(), -want[o].to_numpy()
        ok = np.isfinite(b)
        assert ok.sum() > len(test) - 10
        scale = np.abs(b[ok]).max()
        # the output-error refinement stops at its tolerance, not at the exact optimum: 1e-5 of the largest value
        # on the default drive
        assert np.abs(a[ok] - b[ok]).max() <= 1e-4 * scale, o
    for o in ODD_OUTPUTS:  # not mirrored: 3e-3 to 7e-3 of the largest value off
        p, q = plain.predict(_image(test), mode=mode)[o].to_numpy(), -plain.predict(test, mode=mode)[o].to_numpy()
        ok = np.isfinite(q)
        assert np.abs(p[ok] - q[ok]).max() > 1e-3 * np.abs(q[ok]).max(), o


def test_the_setting_is_saved_and_an_older_file_says_it_was_fitted_without(fitted_extended):
    d = fitted_extended.to_dict()
    assert d["version"] == 6 and d["params"]["mirror"] == "auto"
    assert VehicleIdentifier.from_dict(d).get_params()["mirror"] == "auto"
    d["version"] = 4
    del d["params"]["mirror"]
    assert VehicleIdentifier.from_dict(d).get_params()["mirror"] is False


def test_a_bad_setting_is_refused(train_test):
    from online_lmn import ConfigurationError
    with pytest.raises(ConfigurationError, match="mirror"):
        VehicleIdentifier("paper", mirror="yes").fit(train_test[0])


def test_a_drive_whose_sensors_are_offset_is_mirrored_about_their_zero(train_test, monkeypatch):
    """ay and the yaw rate offset by 0.1 m/s^2 and -0.006 rad/s (the RAV4 log's size) on the default drive: mirrored
    about the estimated zero, the virtual sensor of ay is nearly as good as on the drive without offsets (0.054
    m/s^2 against 0.053, a bias of -0.006) and the report says which zero; mirrored about zero, the image teaches
    the opposite offset and ay's virtual sensor errs by 0.26 m/s^2 (a bias of -0.18)."""
    import online_lmn.identifier as identifier

    def shifted(df):
        df = df.copy()
        df["ay"] += 0.1
        df["yaw_rate"] -= 0.006
        return df

    train, test = (shifted(d) for d in train_test)
    fit = VehicleIdentifier("extended", mirror=True).fit(train)
    zero = fit.training_report_["ay"]["mirror_zero"]
    assert len(zero) == 1 and abs(zero[0]["ay"] - 0.1) < 0.03 and abs(zero[0]["yaw_rate"] + 0.006) < 0.0012
    assert "mirror_zero" not in fit.training_report_["vx"]
    monkeypatch.setattr(identifier, "sensor_zero", lambda d: {})
    about_zero = VehicleIdentifier("extended", mirror=True).fit(train)

    def ay_error(model):  # the virtual sensor's RMSE and mean error on the test part
        scores, pred = model.score(test, mode="virtual-sensor", return_predictions=True)  # one run for both
        return scores["ay"]["rmse"], abs(np.nanmean((pred["ay"] - test["ay"]).to_numpy()))

    rmse, bias = ay_error(fit)
    assert rmse <= 0.07 and bias <= 0.02
    rmse, bias = ay_error(about_zero)
    assert rmse > 0.15 and bias > 0.1  # the offset learned with the wrong sign
