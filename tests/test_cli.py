import json

import pandas as pd
import pytest

from online_lmn import simulate
from online_lmn.cli import main

from conftest import cli_drive_and_model, write_can_log


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return cli_drive_and_model(tmp_path_factory.mktemp("cli"), 600, 3, "--regressors", "extended")


def test_evaluate_json_and_predictions(files, capsys):
    capsys.readouterr()
    pred = files / "pred.csv"
    rc = main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--json", "--predictions", str(pred)])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["outputs"]) == {"vx", "ay", "yaw_rate"}
    for s in report["outputs"].values():
        assert set(s) >= {"rmse", "nmse", "n", "max_abs"} and s["n"] == 598
    p = pd.read_csv(pred)
    assert list(p.columns) == ["t", "vx", "ay", "yaw_rate"]
    assert len(p) == 600
    assert p.iloc[:2, 1:].isna().all().all() and p.iloc[2:, 1:].notna().all().all()
    # without --mode: the virtual sensors, and one step ahead beside them, never instead of them
    from online_lmn import VehicleIdentifier
    ident, df = VehicleIdentifier.load(files / "model.json"), pd.read_csv(files / "drive.csv")
    assert report["mode"] == "virtual-sensor" and report["outputs"] == ident.score(df, "virtual-sensor")
    assert report["beside"] == {"mode": "one-step", "outputs": ident.score(df, "one-step")}
    pd.testing.assert_frame_equal(p, ident.predict(df, "virtual-sensor"), check_dtype=False, rtol=1e-9)  # (%.10g)
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--mode", "one-step", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)  # a mode asked for: that mode alone
    assert report["mode"] == "one-step" and "beside" not in report
    assert report["outputs"] == ident.score(df, "one-step")
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv")]) == 0
    text = capsys.readouterr().out
    assert "(virtual-sensor, 600 rows)" in text and "(beside it: one-step)" in text


def test_evaluate_online_json_predictions_and_state(files, capsys, tmp_path):
    df = pd.read_csv(files / "drive.csv")
    df.loc[100:120, "ay"] = float("nan")  # a measurement outage: the online identifier bridges it
    data = tmp_path / "gap.csv"
    df.to_csv(data, index=False)
    capsys.readouterr()
    pred, state = tmp_path / "pred.csv", tmp_path / "state.json"
    rc = main(["evaluate", str(files / "model.json"), str(data), "--online", "--json", "--predictions", str(pred),
               "--state", str(state)])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["mode"] == "online" and report["counters"]["missing_outputs"] == 21
    assert report["modes"]["ay"]["virtual-sensor"] >= 21
    assert report["outputs"]["ay"]["n"] == 600 - 2 - 21  # scored where a measurement exists
    beside = report["beside"]  # without --mode: each sensor out in turn beside it, on learners of their own
    assert beside["mode"] == "online virtual-sensor" and {o: c["ticks"] for o, c in beside["counters"].items()} == {
        "vx": 600, "ay": 600, "yaw_rate": 600}
    capsys.readouterr()
    assert main(["evaluate", str(files / "model.json"), str(data), "--online", "--mode", "virtual-sensor",
                 "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert alone["mode"] == beside["mode"] and "beside" not in alone and alone["outputs"] == beside["outputs"]
    p = pd.read_csv(pred)
    assert list(p.columns) == ["t", "vx", "ay", "yaw_rate"] and len(p) == 600
    assert p["ay"].iloc[100:121].notna().all()  # estimates exist through the outage
    from online_lmn import OnlineIdentifier, VehicleIdentifier
    assert OnlineIdentifier.load(state, VehicleIdentifier.load(files / "model.json")).counters_["ticks"] == 600
    # covariance resetting off: the learner saved says so, and nothing was reset
    assert main(["evaluate", str(files / "model.json"), str(data), "--online", "--reset-factor", "1", "--state",
                 str(state)]) == 0
    off = OnlineIdentifier.load(state, VehicleIdentifier.load(files / "model.json"))
    assert off.reset_factor == 1.0 and off.counters_["covariance_resets"] == 0
    assert main(["evaluate", str(files / "model.json"), str(data), "--online", "--reset-factor", "0.5"]) == 2
    assert "error: --reset-factor must be in [1, inf), got 0.5" in capsys.readouterr().err


def test_evaluate_online_virtual_sensor_from_a_learned_state(files, capsys, tmp_path):
    """A learner saved after one drive (--state) resumes on the next (--resume: learned state kept, lag history
    afresh) and runs each output's virtual sensor in turn, the others learning: the estimates are the Python API's
    (studies.online_virtual_sensor) to the CSV's digits."""
    import numpy as np

    from online_lmn import OnlineIdentifier, VehicleIdentifier
    from online_lmn.studies import online_virtual_sensor
    df = pd.read_csv(files / "drive.csv")
    first, second = tmp_path / "first.csv", tmp_path / "second.csv"
    df.iloc[:300].to_csv(first, index=False)
    df.iloc[300:].to_csv(second, index=False)
    model, state, pred = files / "model.json", tmp_path / "state.json", tmp_path / "pred.csv"
    assert main(["evaluate", str(model), str(first), "--online", "--state", str(state)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(model), str(second), "--online", "--resume", str(state), "--mode", "virtual-sensor",
                 "--json", "--predictions", str(pred)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["mode"] == "online virtual-sensor" and report["resumed"] == str(state)
    for o in ("vx", "ay", "yaw_rate"):
        assert report["outputs"][o]["n"] == 300 - 2  # scored after the initial conditions
        assert report["modes"][o]["virtual-sensor"] == 300 - 2
        c = report["counters"][o]
        assert c["ticks"] == 600 and c["missing_outputs"] == 300 - 2  # the first drive's 300 ticks resumed
        assert c["updates"] > 0  # the other outputs' networks learned
    ident = VehicleIdentifier.load(model)

    def resumed():
        online = OnlineIdentifier.load(state, ident)
        online.new_drive()
        return online
    api, _ = online_virtual_sensor(resumed, df.iloc[300:].reset_index(drop=True))
    p = pd.read_csv(pred)
    assert p.iloc[:2, 1:].isna().all().all()
    for o in ("vx", "ay", "yaw_rate"):
        np.testing.assert_allclose(p[o].to_numpy()[2:], api[o].to_numpy()[2:], rtol=1e-9, atol=1e-12)
    fresh, _ = online_virtual_sensor(lambda: OnlineIdentifier(ident), df.iloc[300:].reset_index(drop=True))
    assert not np.allclose(fresh["ay"].to_numpy()[2:], api["ay"].to_numpy()[2:])  # what was learned counts


def test_evaluate_online_learning_for_free_run(files, capsys, tmp_path):
    """``--learning simulation``: the learner fits each network's virtual sensor (output error), as
    ``OnlineIdentifier(training="simulation")`` does, to the CSV's digits; it learns apart from the default."""
    import numpy as np

    from online_lmn import OnlineIdentifier, VehicleIdentifier
    from online_lmn.studies import prequential
    df = pd.read_csv(files / "drive.csv")
    ident = VehicleIdentifier.load(files / "model.json")
    preds = {}
    for learning in ("simulation", "one-step"):
        preds[learning] = tmp_path / f"{learning}.csv"
        assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--online", "--learning",
                     learning, "--json", "--predictions", str(preds[learning])]) == 0
        assert json.loads(capsys.readouterr().out)["learning"] == dict.fromkeys(("vx", "ay", "yaw_rate"), learning)
    api = prequential(OnlineIdentifier(ident, training="simulation"), df)
    p, q = pd.read_csv(preds["simulation"]), pd.read_csv(preds["one-step"])
    for o in ("vx", "ay", "yaw_rate"):
        np.testing.assert_allclose(p[o].to_numpy()[2:], api[o].to_numpy()[2:], rtol=1e-9, atol=1e-12)
    assert not np.allclose(p["yaw_rate"].to_numpy()[2:], q["yaw_rate"].to_numpy()[2:])
    # per output: the yaw rate for free run, the others one step ahead
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--online", "--learning",
                 "yaw_rate=simulation", "--predictions", str(preds["one-step"])]) == 0
    api = prequential(OnlineIdentifier(ident, training={"yaw_rate": "simulation"}), df)
    p = pd.read_csv(preds["one-step"])
    for o in ("vx", "ay", "yaw_rate"):
        np.testing.assert_allclose(p[o].to_numpy()[2:], api[o].to_numpy()[2:], rtol=1e-9, atol=1e-12)
    # both ways: with every sensor working, the one-step set estimates, learned as by equation error alone
    both = tmp_path / "both.csv"
    capsys.readouterr()
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--online", "--learning", "both",
                 "--predictions", str(both)]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(both), q)
    assert "learned" in capsys.readouterr().out  # the text report names each output's learning
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--online", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["learning"] == {"vx": "one-step", "ay": "one-step", "yaw_rate": "both"}
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--online", "--learning",
                 "yaw=simulation"]) == 2
    assert "training: {'yaw': 'simulation'} is not output" in capsys.readouterr().err


def test_evaluate_simulation_mode_text(files, capsys):
    capsys.readouterr()
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--mode", "simulation"]) == 0
    assert "simulation" in capsys.readouterr().out


def test_bad_input_gives_clear_error(files, tmp_path, capsys):
    df = pd.read_csv(files / "drive.csv")
    df.loc[10, "steer"] = float("nan")
    bad = tmp_path / "bad.csv"
    df.to_csv(bad, index=False)
    capsys.readouterr()
    assert main(["evaluate", str(files / "model.json"), str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "'steer', row 10" in err
    assert main(["evaluate", str(tmp_path / "missing.json"), str(bad)]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_demo_runs_and_writes_report(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    pytest.importorskip("sklearn")
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "FAIL" not in text and "Tables 2-4" in text
    report = json.loads((out / "report.json").read_text())
    assert all(c["ok"] for c in report["checks"])
    assert "over sensor outages of each length" in text
    outages = report["outages"]  # the whole test part as one outage is the virtual-sensor table's run
    assert outages["LMN"]["whole"] == report["offline"]["extended"]["LMN-sim"]["scores"]["virtual-sensor"]
    assert outages["1-track"]["whole"] == report["single_track"]["scores"]["virtual-sensor"]
    vx = [outages["LMN"][label]["vx"]["rmse"] for label in ("1 s", "10 s", "whole")]
    assert vx == sorted(vx)
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) >= 7 and pngs[0].startswith("fig05")
    assert (out / "model_paper.json").exists()


def test_convert_errors_are_clear(tmp_path, capsys):
    bad = tmp_path / "broken.blf"
    bad.write_bytes(b"garbage")
    assert main(["convert", str(bad), "-o", str(tmp_path / "x.csv")]) == 2
    assert "broken.blf: cannot read CAN log before its first frame" in capsys.readouterr().err
    m = tmp_path / "m.toml"
    m.write_text('[signals.steer]\nmessage = "NOPE"\nsignal = "S"\nunit = "rad"\n'
                 '[signals.slip_fl]\nmessage = "NOPE"\nsignal = "A"\n'
                 '[signals.slip_fr]\nmessage = "NOPE"\nsignal = "B"\n')
    log = tmp_path / "empty.asc"
    log.write_text("")
    assert main(["convert", str(log), "--map", str(m), "-o", str(tmp_path / "x.csv")]) == 2
    assert "none of the messages it reads (['NOPE']) is in the DBC: is it the DBC this map is written for (--dbc" \
        in capsys.readouterr().err  # another car's map with our DBC
    m.write_text(m.read_text().replace('"NOPE"\nsignal = "A"', '"LMN_WHEEL_SLIP"\nsignal = "SLIP_FL"'))
    assert main(["convert", str(log), "--map", str(m), "-o", str(tmp_path / "x.csv")]) == 2
    assert "message 'NOPE' is not in the DBC" in capsys.readouterr().err


def test_evaluate_virtual_sensor_json_predictions_and_compare(files, capsys, tmp_path):
    st = tmp_path / "st.json"
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track", "-o", str(st)]) == 0
    capsys.readouterr()
    pred = tmp_path / "vs.csv"
    rc = main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--mode", "virtual-sensor", "--json",
               "--predictions", str(pred), "--compare", str(st)])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["mode"] == "virtual-sensor"
    for s in report["outputs"].values():
        assert set(s) >= {"rmse", "nmse", "n", "max_abs", "saturated"} and s["n"] == 598
    assert set(report["compare"]["rmse_ratio"]) == {"ay", "yaw_rate"}
    p = pd.read_csv(pred)
    assert list(p.columns) == ["t", "vx", "ay", "yaw_rate"] and len(p) == 600
    from online_lmn import VehicleIdentifier
    want = VehicleIdentifier.load(files / "model.json").predict(pd.read_csv(files / "drive.csv"), "virtual-sensor")
    assert abs(p["ay"] - want["ay"]).max() < 1e-8  # each column is that output's own virtual-sensor run
    assert main(["evaluate", str(st), str(files / "drive.csv")]) == 0  # the single-track model: virtual sensor
    assert "virtual-sensor" in capsys.readouterr().out


def test_the_single_track_fit_options(files, capsys, tmp_path):
    """``--no-zero-errors`` and ``--prior-std none`` give the issue's six-parameter, pure output-error fit; they are
    refused for the LMN, and a prior that is neither a number nor 'none' is a usage error."""
    st = tmp_path / "st.json"
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track", "--no-zero-errors", "--prior-std", "none",
                 "-o", str(st)]) == 0
    assert json.loads(capsys.readouterr().out)["zero_errors"] == {"ay": 0.0, "yaw_rate": 0.0, "steer": 0.0}
    from online_lmn.baselines import SingleTrack
    pure = SingleTrack.load(st)
    assert pure.offsets is False and pure.prior_std is None
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track", "--prior-std", "1.5", "-o",
                 str(st)]) == 0
    assert SingleTrack.load(st).prior_std == 1.5
    capsys.readouterr()
    assert main(["fit", str(files / "drive.csv"), "--prior-std", "3", "-o", str(tmp_path / "m.json")]) == 2
    assert "only apply with --model single-track" in capsys.readouterr().err
    assert main(["fit", str(files / "drive.csv"), "--initial", "a=1.3", "-o", str(tmp_path / "m.json")]) == 2
    assert "only apply with --model single-track" in capsys.readouterr().err
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track", "--prior-std", "-1", "-o",
                 str(st)]) == 2
    assert "prior_std must be None or in (0, inf)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["fit", str(files / "drive.csv"), "--model", "single-track", "--prior-std", "wide", "-o", str(st)])
    assert "a positive number or 'none'" in capsys.readouterr().err


def test_the_single_track_fit_starts_from_a_known_car(files, capsys, tmp_path):
    """``--initial NAME=VALUE`` gives the car's known values: the fit starts there and the prior pulls there (a
    tight prior holds them; the rest stay the compact car's start), and the model file keeps them."""
    from online_lmn.baselines import SingleTrack
    from online_lmn.singletrack import INITIAL
    st = tmp_path / "st.json"
    known = {"a": 1.45, "b": 1.35, "kappa": 0.75}
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track", "--prior-std", "0.001", "-o", str(st)]
                + [f"--initial={k}={v}" for k, v in known.items()]) == 0
    fitted = json.loads(capsys.readouterr().out)["single_track"]
    for k, v in (INITIAL | known).items():
        assert fitted[k] == pytest.approx(v, rel=0.01), k
    assert SingleTrack.load(st).initial == known
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track-ekf", "--initial", "a=1.45", "-o",
                 str(tmp_path / "ekf.json")]) == 0
    capsys.readouterr()
    for bad, says in (("mass=1500", "NAME one of cf, cr, a, b, kappa, g"), ("a", "NAME one of"),
                      ("a=long", "a: a number"), ("b=0", "b: a positive, finite number"),
                      ("g=nan", "g: a positive, finite number")):
        with pytest.raises(SystemExit):
            main(["fit", str(files / "drive.csv"), "--model", "single-track", "--initial", bad, "-o", str(st)])
        assert says in capsys.readouterr().err, bad


def test_fit_and_evaluate_the_single_track_filter(files, capsys, tmp_path):
    ekf = tmp_path / "ekf.json"
    assert main(["fit", str(files / "drive.csv"), "--model", "single-track-ekf", "-o", str(ekf)]) == 0
    fitted = json.loads(capsys.readouterr().out)
    assert set(fitted["measurement_noise"]) == {"ay", "yaw_rate"}
    assert set(fitted["zero_errors"]) == {"ay", "yaw_rate", "steer"}
    assert main(["evaluate", str(ekf), str(files / "drive.csv"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    from online_lmn.baselines import SingleTrackEKF
    want = SingleTrackEKF.load(ekf).score(pd.read_csv(files / "drive.csv"))
    assert report["mode"] == "virtual-sensor" and report["outputs"]["yaw_rate"]["rmse"] == want["yaw_rate"]["rmse"]
    assert main(["evaluate", str(ekf), str(files / "drive.csv"), "--online"]) == 2
    assert "the single-track models have none" in capsys.readouterr().err


def test_the_learner_beside_the_online_baseline(files, capsys, tmp_path):
    """``evaluate --online --compare``: the other model runs as it would (an LMN frozen, the EKF adapting)."""
    from online_lmn import VehicleIdentifier
    from online_lmn.baselines import SingleTrackEKF
    model, drive, ekf, state = (str(p) for p in (files / "model.json", files / "drive.csv", tmp_path / "ekf.json",
                                                 tmp_path / "state.json"))
    assert main(["fit", drive, "--model", "single-track-ekf", "-o", ekf]) == 0
    assert main(["evaluate", model, drive, "--online", "--state", state]) == 0  # the learner, learned on the drive
    capsys.readouterr()
    assert main(["evaluate", model, drive, "--online", "--resume", state, "--mode", "virtual-sensor", "--compare", ekf,
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    df = pd.read_csv(drive)
    want = SingleTrackEKF.load(ekf).score(df)  # the filter's own virtual sensors, adapting as it runs
    assert report["mode"] == "online virtual-sensor" and report["compare"]["outputs"] == want
    assert report["compare"]["rmse_ratio"] == {o: report["outputs"][o]["rmse"] / want[o]["rmse"]
                                               for o in ("ay", "yaw_rate")}
    assert main(["evaluate", model, drive, "--online", "--compare", model, "--json"]) == 0  # one step ahead, frozen
    report = json.loads(capsys.readouterr().out)
    assert report["compare"]["outputs"] == VehicleIdentifier.load(model).score(df, "one-step")
    for one_step in (["--online"], ["--mode", "one-step"]):  # one step ahead the single-track models have none
        assert main(["evaluate", model, drive, *one_step, "--compare", ekf]) == 2
        assert "the single-track models estimate an output only without its sensor" in capsys.readouterr().err
    assert main(["evaluate", model, drive, "--compare", ekf, "--json"]) == 0  # without --mode: virtual sensors
    report = json.loads(capsys.readouterr().out)
    assert report["mode"] == "virtual-sensor" and report["compare"]["outputs"] == want


@pytest.mark.parametrize("extra, message", [(["--online", "--mode", "simulation"], "drop --mode"),
                                            (["--state", "s.json"], "--state only applies with --online"),
                                            (["--forgetting", "0.99"], "--forgetting only applies"),
                                            (["--learning", "simulation"], "--learning only applies"),
                                            (["--reset-factor", "1"], "--reset-factor only applies"),
                                            (["--resume", "s.json"], "--resume only applies with --online"),
                                            (["--online", "--mode", "virtual-sensor", "--state", "s.json"],
                                             "runs one per output")])
def test_contradictory_evaluate_options_are_errors(files, capsys, extra, message):
    capsys.readouterr()
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), *extra]) == 2
    assert message in capsys.readouterr().err


def test_simulate_another_vehicle_and_fit_its_driven_axle(tmp_path, capsys):
    drive = tmp_path / "rwd.csv"
    assert main(["simulate", "-n", "600", "--vehicle", "rwd", "--scenario", "city", "-o", str(drive)]) == 0
    assert json.loads(capsys.readouterr().out)["vehicle"] == "rwd"
    assert {"slip_rl", "slip_rr"} <= set(pd.read_csv(drive).columns)
    model = tmp_path / "m.json"
    assert main(["fit", str(drive), "-o", str(model), "--regressors", "extended", "--drive", "rwd",
                 "--training", "one-step"]) == 0
    assert json.loads(model.read_text())["params"]["drive"] == "rwd"
    assert "warning" not in capsys.readouterr().err
    # the front-wheel-drive default on this car reads its undriven wheels: the fit says so, and goes on
    assert main(["fit", str(drive), "-o", str(model), "--training", "one-step"]) == 0
    err = capsys.readouterr().err
    assert "warning: " in err and "under traction the rear slips follow the acceleration" in err, err
    assert "is it a rear-wheel-drive car (--drive rwd" in err
    assert json.loads(model.read_text())["params"]["drive"] == "fwd"


def test_fit_estimation_is_the_identifier_s(files, capsys, tmp_path):
    from online_lmn import VehicleIdentifier
    default = VehicleIdentifier.load(files / "model.json")
    vx = default.training_report_["vx"]
    assert default.get_params()["estimation"] == "auto"
    assert vx["estimation"] == ("global" if vx["holdout_free_run_rmse_global"] < vx["holdout_free_run_rmse_local"]
                                else "local")
    local = tmp_path / "local.json"
    capsys.readouterr()
    assert main(["fit", str(files / "drive.csv"), "--regressors", "extended", "--estimation", "local",
                 "-o", str(local)]) == 0
    assert {o["estimation"] for o in json.loads(capsys.readouterr().out)["outputs"].values()} == {"local"}
    back = VehicleIdentifier.load(local)
    assert back.get_params()["estimation"] == "local"
    assert {r["estimation"] for r in back.training_report_.values()} == {"local"}
    with pytest.raises(SystemExit):
        main(["fit", str(files / "drive.csv"), "--estimation", "both", "-o", str(local)])


def test_evaluate_says_where_the_drive_leaves_the_training_range(files, capsys, tmp_path):
    """A model applied to a drive unlike its training drives (a slow town drive, for a model of a default drive)
    scores its networks' extrapolation: evaluate counts the rows whose measured regressors lie outside the training
    range by more than the online flag's margin, names the regressors, and says so in the text."""
    import numpy as np

    from online_lmn import VehicleIdentifier
    from online_lmn.envelope import EXTRAPOLATION_MARGIN
    model = str(files / "model.json")
    ident = VehicleIdentifier.load(model)
    own = ident.outside_training_range(pd.read_csv(files / "drive.csv"))  # (the range: its rows less the hold-out)
    assert all(v["n"] == 598 and v["rows"] < 0.05 * v["n"] for v in own.values()), own
    town = tmp_path / "town.csv"
    assert main(["simulate", "-n", "300", "--seed", "5", "--scenario", "city", "-o", str(town)]) == 0
    capsys.readouterr()
    assert main(["evaluate", model, str(town), "--json"]) == 0
    outside = json.loads(capsys.readouterr().out)["outside_training_range"]
    assert set(outside) == {"vx", "ay", "yaw_rate"} and all(v["n"] == 298 for v in outside.values())
    vx = outside["vx"]
    assert vx["rows"] >= 0.5 * vx["n"] and {"vx(k-1)", "yaw_rate(k-1)"} <= set(vx["terms"])  # slower, tighter turns
    counts = list(vx["terms"].values())
    assert counts == sorted(counts, reverse=True) and max(counts) <= vx["rows"]  # most often first
    # the count of one regressor by hand: vx(k-1) scaled as the network scales it
    df, net = pd.read_csv(town), ident.networks_["vx"]
    j = ident.specs_["vx"].names.index("vx(k-1)")
    z = (df["vx"].to_numpy()[1:-1] - net.offset[j]) / net.scale[j]
    m = EXTRAPOLATION_MARGIN
    assert vx["terms"]["vx(k-1)"] == int(np.count_nonzero((z < -m) | (z > 1 + m)))
    assert main(["evaluate", model, str(town)]) == 0
    text = capsys.readouterr().out
    assert "outside the training range" in text and "is the drive like those the model was fitted on" in text
    assert main(["evaluate", model, str(files / "drive.csv")]) == 0
    assert "is the drive like those" not in capsys.readouterr().out


def test_convert_says_which_axle_the_slips_say_drives_the_car(tmp_path, capsys):
    """A converted log with both axles' slips says which axle drives the car (``driven_axle``), and, where it is
    not the presets' front-wheel-drive default, the ``--drive`` to fit it with."""
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    for vehicle, axle in (("rwd", "rear"), ("v70", "front")):
        drive = simulate(600, seed=7, params=vehicle)
        write_can_log(tmp_path / f"{vehicle}.log", drive_frames(drive, LMNCodec()))
        capsys.readouterr()
        assert main(["convert", str(tmp_path / f"{vehicle}.log"), "-o", str(tmp_path / f"{vehicle}.csv")]) == 0
        out = capsys.readouterr()
        assert json.loads(out.out)["driven_axle"] == axle
        assert ("fit it with --drive rwd" in out.err) == (axle == "rear"), out.err
