"""Virtual sensors over outages of a given length (online_lmn.outage): each outage a run of its own from the
measured rows before it, for the LMN, the single-track model and its filter, through the API and the CLI."""

import json

import numpy as np
import pytest

from online_lmn import ConfigurationError, OnlineIdentifier
from online_lmn.baselines import SingleTrack, SingleTrackEKF
from online_lmn.cli import main
from online_lmn.metrics import score_outputs
from online_lmn.outage import outage_rows, outage_windows
from online_lmn.persistence import online_state_to_dict
from online_lmn.schema import write_drive_csv
from online_lmn.studies import online_outages, online_virtual_sensor, prequential


@pytest.fixture(scope="module")
def single_tracks(train_test):
    return SingleTrack().fit(train_test[0]), SingleTrackEKF().fit(train_test[0])


def test_outages_cut_the_drive_from_the_first_estimated_row():
    assert outage_rows(4.0) == 40 and outage_rows(0.1) == 1
    assert outage_windows(105, 2, 40) == [(2, 42), (42, 82), (82, 105)]
    for bad in (0.04, 0.0, -1.0, float("nan"), True, "10"):
        with pytest.raises(ConfigurationError, match="outage must be"):
            outage_rows(bad)


def test_each_lmn_outage_is_the_virtual_sensor_run_from_the_rows_before_it(fitted_extended, train_test):
    test = train_test[1].iloc[:300].reset_index(drop=True)
    lag = fitted_extended.max_lag_
    pred = fitted_extended.predict(test, "virtual-sensor", outage=4.0)
    windows = outage_windows(len(test), lag, 40)
    assert len(windows) == 8
    for start, stop in windows:
        alone = fitted_extended.predict(test.iloc[start - lag:stop].reset_index(drop=True), "virtual-sensor")
        for o in fitted_extended.outputs:
            np.testing.assert_array_equal(pred[o].to_numpy()[start:stop], alone[o].to_numpy()[lag:])
    assert pred[fitted_extended.outputs].iloc[:lag].isna().all().all()
    assert pred[fitted_extended.outputs].iloc[lag:].notna().all().all()
    whole = fitted_extended.predict(test, "virtual-sensor")
    longer = fitted_extended.predict(test, "virtual-sensor", outage=len(test) * 0.1)
    assert longer.equals(whole)  # one outage as long as the drive: the plain virtual sensor
    scores, scored = fitted_extended.score(test, "virtual-sensor", outage=4.0, return_predictions=True)
    assert scored.equals(pred)
    again = score_outputs({o: test[o].to_numpy() for o in fitted_extended.outputs},
                          {o: pred[o].to_numpy() for o in fitted_extended.outputs})
    assert all(scores[o]["rmse"] == again[o]["rmse"] for o in fitted_extended.outputs)


def test_vx_drifts_with_the_outage_and_the_lateral_outputs_do_not(fitted_extended, train_test):
    rmse = {s: fitted_extended.score(train_test[1], "virtual-sensor", outage=s) for s in (1.0, 10.0, None)}
    assert rmse[1.0]["vx"]["rmse"] < rmse[10.0]["vx"]["rmse"] < rmse[None]["vx"]["rmse"]
    for o in ("ay", "yaw_rate"):  # their errors do not integrate: as large over 1 s as over the whole test part
        assert rmse[1.0][o]["rmse"] == pytest.approx(rmse[None][o]["rmse"], rel=0.1)


def test_outages_are_a_virtual_sensors_only(fitted_extended, single_tracks, train_test):
    for model, mode in ((fitted_extended, "one-step"), (fitted_extended, "simulation"),
                        (single_tracks[0], "simulation"), (single_tracks[1], "simulation")):
        with pytest.raises(ConfigurationError, match="outage is a virtual sensor's"):
            model.predict(train_test[1], mode, outage=5.0)


def test_a_single_track_outage_is_its_run_from_the_warm_up_before_it(single_tracks, train_test):
    model = single_tracks[0]
    test, w = train_test[1].iloc[:200].reset_index(drop=True), single_tracks[0].warmup
    pred = model.predict(test, outage=3.0)
    for start, stop in outage_windows(len(test), w, 30):
        alone = model.predict(test.iloc[start - w:stop].reset_index(drop=True))
        for o in ("ay", "yaw_rate"):
            np.testing.assert_array_equal(pred[o].to_numpy()[start:stop], alone[o].to_numpy()[w:])


def test_the_filters_outage_meets_it_as_both_sensors_left_it(single_tracks, train_test):
    ekf = single_tracks[1]
    test = train_test[1].iloc[:120].reset_index(drop=True)
    before = ekf.get_state()
    pred = ekf.predict(test, outage=5.0)
    assert ekf.get_state() == before  # its own state is left as it was
    for start, stop in outage_windows(len(test), ekf.warmup, 50):
        for o, other in (("ay", "yaw_rate"), ("yaw_rate", "ay")):
            run = ekf.run(test.iloc[:stop], measured=(other,), after=start)  # both sensors, then o out at start
            np.testing.assert_allclose(pred[o].to_numpy()[start:stop], run[o].to_numpy()[start:stop],
                                       rtol=1e-12, atol=0)
    np.testing.assert_allclose(ekf.predict(test, outage=60.0)[["ay", "yaw_rate"]].to_numpy()[ekf.warmup:],
                               ekf.predict(test)[["ay", "yaw_rate"]].to_numpy()[ekf.warmup:], rtol=1e-12)


def test_evaluate_scores_outages_beside_the_single_track_model(fitted_extended, single_tracks, train_test, tmp_path,
                                                                capsys):
    model, st, data = tmp_path / "m.json", tmp_path / "st.json", tmp_path / "test.csv"
    fitted_extended.save(model)
    single_tracks[0].save(st)
    write_drive_csv(train_test[1], data)
    assert main(["evaluate", str(model), str(data), "--outage", "10", "--compare", str(st), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["outage_s"] == 10.0 and report["mode"] == "virtual-sensor"
    ours = fitted_extended.score(train_test[1], "virtual-sensor", outage=10.0)
    theirs = single_tracks[0].score(train_test[1], outage=10.0)
    for o in ("vx", "ay", "yaw_rate"):
        assert report["outputs"][o]["rmse"] == pytest.approx(ours[o]["rmse"], rel=1e-12)
    for o in ("ay", "yaw_rate"):
        assert report["compare"]["outputs"][o]["rmse"] == pytest.approx(theirs[o]["rmse"], rel=1e-12)
    assert report["beside"]["mode"] == "one-step"  # the one-step scores beside it, as without --outage
    assert main(["evaluate", str(model), str(data), "--outage", "10"]) == 0
    assert "(virtual-sensor, outages of 10 s," in capsys.readouterr().out
    for extra, message in ((["--mode", "one-step"], "--outage is a virtual sensor's"),
                           (["--outage", "0"], "outage must be at least one sample")):
        assert main(["evaluate", str(model), str(data), "--outage", "10", *extra]) == 2
        assert message in capsys.readouterr().err


def test_the_learners_outages_each_meet_it_as_every_sensor_left_it(fitted_extended, train_test):
    test = train_test[1].iloc[:160].reset_index(drop=True)
    lag = fitted_extended.max_lag_
    online = OnlineIdentifier(fitted_extended)
    pred, counters = online_outages(online, test, 5.0)
    plain = OnlineIdentifier(fitted_extended)
    prequential(plain, test)  # the outages leave the learner as every sensor made it
    assert online_state_to_dict(online) == online_state_to_dict(plain)
    for start, stop in outage_windows(len(test), lag, 50)[1:3]:
        for o in ("vx", "yaw_rate"):
            alone = OnlineIdentifier(fitted_extended)
            prequential(alone, test.iloc[:start])
            blanked = test.iloc[start:stop].copy()
            blanked[o] = np.nan
            run = prequential(alone, blanked)
            np.testing.assert_array_equal(pred[o].to_numpy()[start:stop], run[o].to_numpy())
            assert (pred[f"{o}_mode"].iloc[start:stop] == "virtual-sensor").all()
    assert pred[list(fitted_extended.outputs)].iloc[:lag].isna().all().all()
    assert counters["vx"]["missing_outputs"] == len(test) - lag  # every outage row of vx ran without its sensor
    once, _ = online_outages(OnlineIdentifier(fitted_extended), test, 60.0)  # longer than the drive
    whole, _ = online_virtual_sensor(lambda: OnlineIdentifier(fitted_extended), test)
    for o in fitted_extended.outputs:
        np.testing.assert_array_equal(once[o].to_numpy(), whole[o].to_numpy())


def test_evaluate_online_scores_the_learners_outages(fitted_extended, train_test, tmp_path, capsys):
    model, data = tmp_path / "m.json", tmp_path / "test.csv"
    fitted_extended.save(model)
    test = train_test[1].iloc[:200].reset_index(drop=True)
    write_drive_csv(test, data)
    assert main(["evaluate", str(model), str(data), "--online", "--outage", "5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["mode"] == "online" and report["beside"]["mode"] == "online virtual-sensor"
    pred, _ = online_outages(OnlineIdentifier(fitted_extended), test, 5.0)
    want = score_outputs({o: test[o].to_numpy() for o in fitted_extended.outputs},
                         {o: pred[o].to_numpy(float) for o in fitted_extended.outputs})
    for o in fitted_extended.outputs:
        assert report["beside"]["outputs"][o]["rmse"] == pytest.approx(want[o]["rmse"], rel=1e-12)
    assert main(["evaluate", str(model), str(data), "--online", "--mode", "one-step", "--outage", "5"]) == 2
    assert "--outage is a virtual sensor's: it applies with --mode virtual-sensor" in capsys.readouterr().err
