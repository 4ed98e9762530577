import json

import numpy as np
import pandas as pd
import pytest

import online_lmn
import online_lmn.envelope
from online_lmn import ConfigurationError, ModelFileError, NotFittedError, VehicleIdentifier
from online_lmn.simulator import NOISE_STD


def test_one_step_and_simulation_agree_on_the_first_step(fitted_extended, train_test):
    test = train_test[1]
    a = fitted_extended.predict(test, "one-step")
    b = fitted_extended.predict(test, "simulation")
    lag = fitted_extended.max_lag_
    assert a.iloc[:lag].isna().all().drop("t").all()
    from online_lmn.regressors import same_tick_outputs
    for c in ("vx", "ay", "yaw_rate"):
        if not same_tick_outputs(fitted_extended.specs_[c]):  # (the yaw rate reads ay(k): measured, or estimated)
            assert a[c].iloc[lag] == pytest.approx(b[c].iloc[lag], abs=1e-12)
        assert not np.allclose(a[c].iloc[lag + 5:], b[c].iloc[lag + 5:])  # free run departs afterwards


def test_predict_does_not_change_the_model(fitted_paper, train_test):
    before = json.dumps(fitted_paper.to_dict())
    fitted_paper.predict(train_test[1], "simulation")
    assert json.dumps(fitted_paper.to_dict()) == before


def test_save_load_round_trip_is_exact(fitted_extended, train_test, tmp_path):
    p = tmp_path / "model.json"
    fitted_extended.save(p)
    back = VehicleIdentifier.load(p)
    assert back.to_dict() == fitted_extended.to_dict()  # history, information matrices and all
    for mode in ("one-step", "simulation"):
        a, b = fitted_extended.predict(train_test[1], mode), back.predict(train_test[1], mode)
        assert a.equals(b)


def test_corrupt_model_file(fitted_paper, tmp_path):
    p = tmp_path / "model.json"
    fitted_paper.save(p)
    d = json.loads(p.read_text())
    d["outputs"]["ay"]["network"]["theta"] = [[1.0, 2.0]]
    p.write_text(json.dumps(d))
    with pytest.raises(ModelFileError, match=r"model\.json \[ay\].*corrupt"):
        VehicleIdentifier.load(p)
    p.write_text("{")
    with pytest.raises(ModelFileError, match=r"model\.json: corrupt JSON"):
        VehicleIdentifier.load(p)
    p.write_text(json.dumps({"format": "online_lmn.VehicleIdentifier", "version": 99}))
    with pytest.raises(ModelFileError, match="version 99 is not supported"):
        VehicleIdentifier.load(p)


def test_same_seed_same_model():
    df = online_lmn.simulate(400, seed=5)
    a = VehicleIdentifier("extended").fit(df).to_dict()
    b = VehicleIdentifier("extended").fit(online_lmn.simulate(400, seed=5)).to_dict()
    assert a == b


def test_not_fitted_and_bad_mode(train_test):
    with pytest.raises(NotFittedError):
        VehicleIdentifier().predict(train_test[1])
    with pytest.raises(ConfigurationError):
        VehicleIdentifier(training="one-step").fit(train_test[0]).predict(train_test[1], mode="free")


@pytest.mark.parametrize("params, match", [
    ({"max_leaves": "5"}, r"max_leaves must be an integer in \[1, inf\), got '5'"),
    ({"max_leaves": 2.5}, r"max_leaves must be an integer in \[1, inf\), got 2.5"),
    ({"max_leaves": True}, r"max_leaves must be an integer in \[1, inf\), got True"),
    ({"patience": 0}, r"patience must be an integer in \[1, inf\), got 0"),
    ({"smoothness": 0.0}, r"smoothness must be in \(0, inf\), got 0.0"),
    ({"validation_fraction": 1.0}, r"validation_fraction must be in \(0, 1\), got 1.0"),
    ({"min_improvement": -0.01}, r"min_improvement must be in \[0, inf\), got -0.01"),
    ({"range_margin": -0.1}, r"range_margin must be in \[0, inf\), got -0.1"),
    ({"stability_margin": {"yaw": 0.1}},
     r"stability_margin: unknown output 'yaw'; outputs are \['vx', 'ay', 'yaw_rate'\]"),
    ({"shrinkage": "0.1"}, r"shrinkage must be in \[0, inf\), got '0.1'"),
    ({"plausible_range": {"yawrate": (-1.0, 1.0)}},
     r"plausible_range: unknown output 'yawrate'; outputs are \['vx', 'ay', 'yaw_rate'\]"),
])
def test_hyperparameters_out_of_range_are_named_before_the_fit(train_test, params, match):
    with pytest.raises(ConfigurationError, match=match):
        VehicleIdentifier(training="one-step", **params).fit(train_test[0])


def test_saving_onto_a_folder_says_so_and_leaves_nothing_behind(fitted_paper, tmp_path):
    folder = tmp_path / "models"
    folder.mkdir()
    with pytest.raises(IsADirectoryError, match="models is a folder: give the name of a file"):
        fitted_paper.save(folder)
    assert folder.is_dir() and not list(folder.iterdir()) and sorted(p.name for p in tmp_path.iterdir()) == ["models"]


def test_a_numpy_integer_is_an_integer(train_test):
    ident = VehicleIdentifier(training="one-step", max_leaves=np.int64(2)).fit(train_test[0])
    assert max(net.n_leaves for net in ident.networks_.values()) <= 2


def test_paper_protocol_lmn_beats_arx_and_mlp(default_df):
    """Issue 2: with the paper preset, LMN test RMSE <= linear ARX and < MLP for every output."""
    pytest.importorskip("sklearn")
    from online_lmn.studies import offline_study
    study = offline_study(default_df, presets=("paper",), models=("LMN", "ARX", "MLP"), with_single_track=False)
    r = study["results"]["paper"]
    for out in ("vx", "ay", "yaw_rate"):
        lmn = r["LMN"]["scores"]["one-step"][out]["rmse"]
        assert lmn <= r["ARX"]["scores"]["one-step"][out]["rmse"]
        assert lmn < r["MLP"]["scores"]["one-step"][out]["rmse"]


def test_extended_preset_reaches_twice_the_noise_floor(fitted_extended, train_test):
    scores = fitted_extended.score(train_test[1], "one-step")
    for out, sd in NOISE_STD.items():
        assert scores[out]["rmse"] <= 2 * sd, (out, scores[out]["rmse"])
    assert scores["ay"]["n"] == len(train_test[1]) - fitted_extended.max_lag_


def test_rear_wheel_drive_uses_the_rear_slips(tmp_path):
    df = online_lmn.simulate(600, seed=2, scenario="default", params="rwd")
    assert (df["slip_rl"].abs() > 0).mean() > 0.9 and df.attrs["vehicle"] == "rwd"
    ident = VehicleIdentifier("extended", drive="rwd", training="one-step").fit(df)
    assert all("slip_fl" not in n for s in ident.specs_.values() for n in s.names)
    p = tmp_path / "rwd.json"
    ident.save(p)
    back = VehicleIdentifier.load(p)
    assert back.drive == "rwd" and back.predict(df).equals(ident.predict(df))
    from online_lmn import DataValidationError
    with pytest.raises(DataValidationError, match="slip_rl"):
        ident.predict(df.drop(columns=["slip_rl"]))


def test_version_1_model_files_still_load(fitted_paper, train_test, tmp_path):
    d = fitted_paper.to_dict()
    d["version"] = 1
    for key in ("drive", "training", "partition", "divisions", "shrinkage", "stability_margin",
                "plausible_range", "range_margin"):
        d["params"].pop(key)
    d.pop("output_range")
    for o in d["outputs"].values():
        o.pop("training")
    p = tmp_path / "v1.json"
    p.write_text(json.dumps(d))
    old = VehicleIdentifier.load(p)
    assert old.bounds_ == online_lmn.envelope.output_bounds(None)  # no training range known: the physical one
    a, b = old.predict(train_test[1]), fitted_paper.predict(train_test[1])
    for c in ("vx", "ay", "yaw_rate"):
        np.testing.assert_array_equal(a[c], b[c])


def test_scores_carry_max_abs_and_saturation(fitted_extended, train_test):
    for mode in ("one-step", "virtual-sensor", "simulation"):
        s = fitted_extended.score(train_test[1], mode)
        for o, v in s.items():
            assert set(v) == {"rmse", "nmse", "n", "max_abs", "saturated"}
            assert v["max_abs"] <= max(abs(b) for b in fitted_extended.bounds_[o])
    report = fitted_extended.training_report_
    assert set(report) == {"vx", "ay", "yaw_rate"} and all("refined" in r for r in report.values())


def test_score_can_return_the_estimates_it_scored(fitted_extended, train_test):
    """One run for both (what ``evaluate --predictions`` writes is what it scored): equal to predict()."""
    from online_lmn.metrics import score_outputs
    test = train_test[1]
    for mode in ("one-step", "virtual-sensor"):
        scores, pred = fitted_extended.score(test, mode, return_predictions=True)
        pd.testing.assert_frame_equal(pred, fitted_extended.predict(test, mode))
        assert scores == fitted_extended.score(test, mode)
        again = score_outputs({o: test[o].to_numpy() for o in scores}, {o: pred[o].to_numpy() for o in scores})
        assert all(again[o]["rmse"] == scores[o]["rmse"] for o in scores)
    _, preds = fitted_extended.score([test.iloc[:300], test.iloc[300:]], "one-step", return_predictions=True)
    assert [len(p) for p in preds] == [300, len(test) - 300]


def test_training_for_free_run_learns_from_the_hold_out_rows(fitted_extended, fitted_extended_unmirrored,
                                                             train_test):
    # the HBT's hold-out (the training part's last fifth) chooses the tree's size; training for free run then
    # re-estimates the leaves on every row, so a network whose output-error refinement was rejected (ay on the
    # drive alone, here) is not left as fitted before the hold-out. One-step training (the paper's method) keeps
    # the leaves as grown.
    one = VehicleIdentifier("extended", training="one-step").fit(train_test[0])
    for ident, refitted in ((fitted_extended, True), (fitted_extended_unmirrored, True), (one, False)):
        for o, net in ident.networks_.items():
            hist = ident.history_[o]
            grown = hist.selected_network
            assert net.splits == grown.splits and net.n_leaves == grown.n_leaves
            if not refitted:
                np.testing.assert_array_equal(net.theta, grown.theta)
            elif not ident.training_report_[o]["refined"]:
                assert np.abs(net.theta - grown.theta).max() > 1e-6 * np.abs(grown.theta).max()
    assert not fitted_extended_unmirrored.training_report_["ay"]["refined"]


def test_the_hold_out_is_cut_into_windows_that_cover_it():
    from online_lmn.identifier import holdout_windows
    assert holdout_windows(2, 352, 100) == [(2, 102), (102, 202), (202, 302), (302, 352)]
    assert holdout_windows(2, 351, 100) == [(2, 102), (102, 202), (202, 351)]  # a stub of 49 rows joins the last
    assert holdout_windows(0, 40, 100) == [(0, 40)]  # a hold-out shorter than a window is one run
    assert holdout_windows(5, 5, 100) == []


def test_the_training_report_gives_the_kept_networks_virtual_sensor_on_the_hold_out(fitted_extended, train_test):
    # what 'online-lmn fit' prints beside each network: its virtual sensor on the hold-out, from before it saw it
    import math

    from online_lmn.identifier import holdout_windows
    df = train_test[0]
    one = VehicleIdentifier("extended", training="one-step").fit(df)  # its leaves never see the hold-out
    lag = one.max_lag_
    n_rows = len(df) - lag
    first = lag + n_rows - one._n_val(n_rows)
    plain = VehicleIdentifier.from_dict(one.to_dict()).set_params(observer=False)  # (vx's and the yaw rate's
    for o in ("vx", "ay", "yaw_rate"):  # published virtual sensors are corrected) the network's own, window by window
        scores = [plain.score(df.iloc[start - lag:stop], "virtual-sensor")[o] for start, stop in
                  holdout_windows(first, len(df))]
        pooled = math.sqrt(sum(s["rmse"] ** 2 * s["n"] for s in scores) / sum(s["n"] for s in scores))
        assert one.training_report_[o]["holdout_virtual_sensor_rmse"] == pytest.approx(pooled, rel=1e-9)
    for o, report in fitted_extended.training_report_.items():  # trained for free run: the network kept
        kept = report["holdout_free_run_rmse_refined" if report["refined"] else "holdout_free_run_rmse_one_step"]
        if "holdout_free_run_rmse_by_mirror" in report:  # (judged on the measured drive, not its image)
            kept = report["holdout_free_run_rmse_by_mirror"]["mirrored" if report["mirrored"] else "drive"]
        assert report["holdout_virtual_sensor_rmse"] == kept
    aicc = VehicleIdentifier("extended", training="one-step", criterion="aicc").fit(df)
    assert all("holdout_virtual_sensor_rmse" not in r for r in aicc.training_report_.values())  # no hold-out


def test_the_hold_out_score_is_the_pooled_error_of_runs_restarted_from_measured_values(fitted_extended, train_test):
    # training for free run scores a candidate network on the hold-out as runs of HOLDOUT_WINDOW rows, each from
    # the measured rows before it: the score is the RMSE of those runs' rows, pooled, and differs from one run
    from online_lmn.freerun import free_run
    from online_lmn.identifier import holdout_windows
    ident, lag = fitted_extended, fitted_extended.max_lag_
    signals = {c: train_test[0][c].to_numpy(float) for c in train_test[0].columns if c != "t"}
    n_rows = len(signals["vx"]) - lag
    first = lag + n_rows - ident._n_val(n_rows)
    windows = holdout_windows(first, len(signals["vx"]))
    assert len(windows) >= 3
    for o in ("vx", "yaw_rate"):
        spec, net = ident.specs_[o], ident.networks_[o]
        score = ident._holdout_free_run(spec, [signals], lag, ident.bounds_)
        err = []
        for start, stop in windows:
            part = {c: v[start - lag:stop] for c, v in signals.items()}
            run = free_run({o: net}, {o: spec}, part, (o,), lag, ident.bounds_)
            err.append(run.estimate[o][lag:] - part[o][lag:])
        err = np.concatenate(err)
        assert len(err) == len(signals[o]) - first
        assert score(net) == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-12)
        whole = {c: v[first - lag:] for c, v in signals.items()}
        one_run = free_run({o: net}, {o: spec}, whole, (o,), lag, ident.bounds_).estimate[o][lag:] - whole[o][lag:]
        assert abs(score(net) - float(np.sqrt(np.mean(one_run ** 2)))) > 1e-9  # the restarts matter
