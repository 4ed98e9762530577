"""The traps of issue 8, each shut by a test that fails without its fix: malformed signal maps, outputs that would
destroy inputs, contradictory or ignored options, too few rows, folders created behind the user's back, file
permissions, strict DBCs, error wording."""

import json
import math
import os
import stat
import warnings

import numpy as np
import pandas as pd
import pytest

from online_lmn import ConfigurationError, DataValidationError, ShortDataWarning, VehicleIdentifier
from online_lmn.canbus.database import load_dbc
from online_lmn.canbus.signal_map import load_signal_map
from online_lmn.cli import main

from conftest import cli_drive_and_model, write_can_log
import online_lmn.schema as online_lmn_schema
from online_lmn.schema import read_drive_csv, write_drive_csv

GOOD_MAP = ('[signals.slip_fl]\nmessage = "LMN_WHEEL_SLIP"\nsignal = "SLIP_FL"\n'
            '[signals.slip_fr]\nmessage = "LMN_WHEEL_SLIP"\nsignal = "SLIP_FR"\n'
            '[signals.steer]\nmessage = "LMN_STEERING"\nsignal = "STEER"\nunit = "rad"\n')


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return cli_drive_and_model(tmp_path_factory.mktemp("traps"), 400, 4, "--training", "one-step")


# ---------------------------------------------------------------- 3. malformed signal maps
@pytest.mark.parametrize("change, match", [
    (('unit = "rad"', 'unit = "rad"\nsign = "minus"'), "sign must be 1 or -1, got 'minus'"),
    (('unit = "rad"', 'unit = "rad"\nscale = "x"'), "scale must be a finite number, got 'x'"),
    (('unit = "rad"', 'unit = "rad"\noffset = []'), "offset must be a finite number, got \\[\\]"),
    (('signal = "STEER"', "signal = 3"), "signal must be a signal name or a non-empty list"),
    (('signal = "STEER"', "signal = []"), "signal must be a signal name or a non-empty list"),
    (('signal = "STEER"', 'signal = ["STEER", 2]'), "signal must be a signal name"),
    (('message = "LMN_STEERING"', "message = 7"), "message must be a non-empty string"),
    (('unit = "rad"', "unit = 1"), "unit must be a string"),
    (('unit = "rad"', 'unit = "rad"\nrange = [1]'), "range must be \\[low, high\\]"),
    (('unit = "rad"', 'unit = "rad"\nvalid = false'), "valid must be a non-empty string"),
    (("", '[frame_ids]\nLMN_ESTIMATE = "zz"\n'), "LMN_ESTIMATE = 'zz' is not a frame id"),
    (("", "[frame_ids]\nLMN_ESTIMATE = 0x40000000\n"), "not a frame id in 0 .. 0x1FFFFFFF"),
    (("", '[bus]\nstrict = "yes"\n'), "strict must be true or false"),
    (("", "[bus]\nspeed = 1\n"), "unknown key"),
    (("", 'slip = 3\n'), "\\[slip\\] must be a table"),
    (("", '[slip]\nmessage = "M"\nfl = "A"\nfr = "B"\nrl = "C"\nrr = "D"\nv_min = "fast"\n'),
     "v_min must be a finite number, got 'fast'"),
])
def test_every_signal_map_field_is_validated(tmp_path, change, match):
    old, new = change
    text = GOOD_MAP.replace(old, new, 1) if old else new + GOOD_MAP
    if new.startswith("[slip]"):  # slips from wheel speeds instead of the two slip signals
        text = new + GOOD_MAP[GOOD_MAP.index("[signals.steer]"):]
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigurationError, match=match) as err:
        load_signal_map(p)
    assert "bad.toml" in str(err.value)


def test_malformed_map_is_exit_2_in_convert_and_serve(tmp_path, files, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(GOOD_MAP.replace("signal = \"STEER\"", "signal = []"))
    log = tmp_path / "x.asc"
    log.write_text("")
    assert main(["convert", str(log), "--map", str(p), "-o", str(tmp_path / "o.csv")]) == 2
    assert main(["serve", "--model", str(files / "model.json"), "--map", str(p), "--max-ticks", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("bad.toml") == 2 and "Traceback" not in err


# ---------------------------------------------------------------- 4. an output equal to an input
def test_an_output_never_overwrites_an_input(files, tmp_path, capsys):
    drive, model = files / "drive.csv", files / "model.json"
    before = {p: p.read_bytes() for p in (drive, model)}
    cwd = os.getcwd()
    os.chdir(files)
    try:
        assert main(["fit", "drive.csv", "-o", "./drive.csv"]) == 2
        assert main(["evaluate", "model.json", "drive.csv", "--predictions", str(model)]) == 2
        assert main(["evaluate", "model.json", "drive.csv", "--online", "--state", "drive.csv"]) == 2
        assert main(["evaluate", "model.json", "drive.csv", "--online", "--state", "s.json", "--predictions",
                     "s.json"]) == 2
        assert main(["serve", "--model", "model.json", "--record", "model.json", "--max-ticks", "1"]) == 2
        log = tmp_path / "l.log.gz"
        log.write_bytes(b"x")
        assert main(["convert", str(log), "-o", str(log)]) == 2
        assert log.read_bytes() == b"x"
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert "refusing to overwrite" in err and "are the same file" in err
    assert {p: p.read_bytes() for p in (drive, model)} == before


# ---------------------------------------------------------------- 8. ignored or contradictory options
@pytest.mark.parametrize("extra, message", [
    (["--max-ticks", "-1"], "--max-ticks must be at least 1"),
    (["--max-ticks", "0"], "--max-ticks must be at least 1"),
    (["--state-interval", "0"], "--state-interval must be positive"),
    (["--frame-id", "NOSUCH=0x100"], "frame id given for \\['NOSUCH'\\]"),
    (["--frame-id", "LMN_ESTIMATE=0x20000000"], "not a frame id in 0 .. 0x1FFFFFFF"),
    (["--frame-id", "LMN_ESTIMATE=zz"], "is not a frame id"),
    (["--frame-id", "LMN_ESTIMATE=0x800"], "online_lmn's messages are standard CAN frames, whose ids are 11-bit"),
])
def test_bad_serve_options_are_errors(files, capsys, extra, message):
    import re
    assert main(["serve", "--model", str(files / "model.json"), *extra]) == 2
    assert re.search(message, capsys.readouterr().err)


def test_serve_refuses_a_map_that_does_not_give_the_models_inputs(tmp_path, capsys):
    """A rear-wheel-drive model served with a map without ``slip_rl`` started, and then held its estimates on every
    tick (an input never arrives), publishing nothing valid. It is an error now, before a state is touched or a bus
    opened; the service's own constructor checks the same for the Python API."""
    from online_lmn import OnlineIdentifier, simulate
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.service import IdentifierService
    drive = simulate(300, seed=3, params="rwd")
    model = tmp_path / "rwd.json"
    VehicleIdentifier("paper", training="one-step", drive="rwd").fit(drive).save(model)
    text = load_signal_map("identity").path.read_text().replace('name = "identity"', 'name = "norl"')
    (tmp_path / "norl.toml").write_text(text.replace('[signals.slip_rl]\nmessage = "LMN_WHEEL_SLIP"\nsignal = '
                                                     '"SLIP_RL"\n', ""))
    state = tmp_path / "state.json"
    state.write_text("{}")  # unusable: a service that started would have renamed it aside
    assert main(["serve", "--model", str(model), "--map", str(tmp_path / "norl.toml"), "-i", "virtual", "-c",
                 "inputs", "--state", str(state), "--max-ticks", "1"]) == 2
    assert ("error: the model reads slip_rl, which the signal map 'norl' does not give (it gives ay, slip_fl, "
            "slip_fr, slip_rr, steer, vx, yaw_rate); a rear-wheel-drive car's rear slips come from its wheel speeds "
            'with [slip] reference = "front"') in capsys.readouterr().err
    assert state.read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == ["norl.toml", "rwd.json",
                                                                                        "state.json"]
    codec = LMNCodec()
    with pytest.raises(ConfigurationError, match="the model reads slip_rl"):
        IdentifierService(OnlineIdentifier(VehicleIdentifier.load(model)), load_signal_map(tmp_path / "norl.toml"),
                          codec.db, codec)


def test_a_front_wheel_drive_table_replayed_to_a_rear_wheel_drive_model_publishes_nothing_valid(tmp_path):
    """A drive table without the rear slips went on the bus with 0 for them (the slip frame had no way to say "not
    available"), and a rear-wheel-drive model served there read the zeros as measured slips: valid estimates of a car
    that, to it, never spun its driven wheels. The slips go out as not available (SNA) now: the model holds, and no
    estimate on the bus is marked valid. The same rows with the rear slips given as 0 do publish valid ones (what the
    bus carried before)."""
    import can
    from online_lmn import OnlineIdentifier, simulate
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    from online_lmn.canbus.service import IdentifierService
    drive = simulate(300, seed=3, params="rwd")
    ident = VehicleIdentifier("paper", training="one-step", drive="rwd").fit(drive)
    rows = drive.iloc[200:260].reset_index(drop=True)

    def served(table, channel):
        codec = LMNCodec()
        with can.Bus(interface="virtual", channel=channel) as tx, \
                can.Bus(interface="virtual", channel=channel) as rx:
            est = []
            service = IdentifierService(OnlineIdentifier(ident), load_signal_map("identity"), codec.db, codec,
                                        bus=tx, on_estimate=lambda t, e: est.append(e))
            service.process(drive_frames(table, LMNCodec()))
            sent = []
            while (msg := rx.recv(timeout=0.2)) is not None:
                if msg.arbitration_id == codec.frame_id["LMN_ESTIMATE"]:
                    sent.append(codec.decode("LMN_ESTIMATE", msg.data))
        return est, sent

    est, sent = served(rows.drop(columns=["slip_rl", "slip_rr"]), "rwd-no-rear")
    assert len(sent) == len(est) == 60
    assert all(e[o].mode == "held" for e in est[5:] for o in ident.outputs)
    assert not any(f[f"{s}_EST_VALID"] for f in sent for s in ("VX", "AY", "YAW_RATE"))
    est, sent = served(rows.assign(slip_rl=0.0, slip_rr=0.0), "rwd-zero-rear")
    assert sum(f["VX_EST_VALID"] for f in sent) > 40  # zeros are measurements


# ---------------------------------------------------------------- 9. too few rows: one rule, one message
def test_too_few_rows_one_rule_one_message(files, tmp_path, capsys):
    df = pd.read_csv(files / "drive.csv")
    ident = VehicleIdentifier.load(files / "model.json")
    lag = ident.max_lag_
    for n in (1, 3, lag + 9):
        short = tmp_path / f"short{n}.csv"
        write_drive_csv(df.iloc[:n], short)
        for extra in ([], ["--online"], ["--mode", "virtual-sensor"]):
            assert main(["evaluate", str(files / "model.json"), str(short), *extra, "--predictions",
                         str(tmp_path / "p.csv")]) == 2
            err = capsys.readouterr().err
            assert f"short{n}.csv: {n} row{'s' if n > 1 else ''}, but at least {lag + 10} are needed" in err
        assert not (tmp_path / "p.csv").exists()  # no NaN files written
    write_drive_csv(df.iloc[:lag + 10], tmp_path / "enough.csv")
    assert main(["evaluate", str(files / "model.json"), str(tmp_path / "enough.csv"), "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)["outputs"]
    assert all(s["n"] == 10 and s["nmse"] < 1e3 for s in scores.values())
    write_drive_csv(df.iloc[:15], tmp_path / "tiny.csv")
    assert main(["fit", str(tmp_path / "tiny.csv"), "-o", str(tmp_path / "m.json")]) == 2
    assert "tiny.csv: 15 rows, but at least" in capsys.readouterr().err  # the file, not "training data"


def test_a_fit_too_short_for_its_parameters_warns_and_says_how_many_rows(files, tmp_path, capsys):
    df = pd.read_csv(files / "drive.csv")
    write_drive_csv(df.iloc[:30], tmp_path / "short.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("default", ShortDataWarning)  # as outside the suite (its configuration makes it an error)
        assert main(["fit", str(tmp_path / "short.csv"), "-o", str(tmp_path / "m.json")]) == 0  # fitted all the same
    err = capsys.readouterr().err
    assert ("warning: " + str(tmp_path / "short.csv") + ": 28 rows to fit (after 2 of initial conditions per drive), "
            "fewer than 5 per parameter of a local model: the networks of vx (9 parameters, 45 rows needed), ay (13, "
            "65), yaw_rate (15, 75)") in err
    assert VehicleIdentifier.load(tmp_path / "m.json").n_train_ == 30
    ext = VehicleIdentifier("extended", training="one-step")  # 15 parameters for the yaw rate: 75 rows after 2
    with pytest.warns(ShortDataWarning, match=r"training data: 74 rows .* the networks of yaw_rate \(15 parameters, "
                                              r"75 rows needed\) are poorly determined") as record:
        ext.fit(df.iloc[:76])
    assert len(record) == 1 and "ay" not in str(record[0].message).split("networks of")[1]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ShortDataWarning)
        ext.fit(df.iloc[:77])
        ext.fit([df.iloc[:40], df.iloc[40:80]])  # the drives' rows count together: 76 after their initial ones
    with pytest.warns(ShortDataWarning, match=r"^2 training drives: 66 rows"):
        ext.fit([df.iloc[:35], df.iloc[35:70]])


def test_a_signal_that_never_moves_warns_and_its_learner_runs(monkeypatch):
    """A straight line without noise: steering, ay and the yaw rate are 0 on every row. The fit predicts ay and the
    yaw rate exactly, so their residual variance is 0, and the online learner's first update divided by it
    (``ZeroDivisionError`` from the compiled RLS: the process down). Now the fit warns, naming the signals, and
    the learner runs on this drive and on a drive that turns, with the networks of the constant outputs held to
    their training range, flagged implausible."""
    from online_lmn import ConstantSignalWarning, OnlineIdentifier, kernels, simulate
    drive = simulate(500, seed=5, noise=False)
    drive[["steer", "ay", "yaw_rate"]] = 0.0
    with pytest.warns(ConstantSignalWarning, match=r"^training data: steer = 0, ay = 0, yaw_rate = 0 on every row: "
                                                   r"the networks cannot learn how the outputs depend on them; ay, "
                                                   r"yaw_rate are held near that value") as record:
        ident = VehicleIdentifier("paper", training="one-step").fit(drive)
    assert len(record) == 1 and ident.noise_var_["ay"] == ident.noise_var_["yaw_rate"] == 0.0
    turning = simulate(300, seed=6)
    for compiled in ((True, False) if kernels.available() else (False,)):
        monkeypatch.setenv("ONLINE_LMN_COMPILED", "1" if compiled else "0")
        for rows in (drive, turning):
            online = OnlineIdentifier(ident, min_excitation=0.0)
            assert online.leaves_.compiled == compiled
            out = [online.step(r) for r in rows.to_dict("records")]
            assert all(math.isfinite(e[o].value) for e in out[5:] for o in ("vx", "ay", "yaw_rate"))
            assert np.isfinite(online.leaves_.theta_).all() and online.counters_["updates"] > 0
        lo, hi = ident.bounds_["ay"]  # 0 +- 0.075 m/s^2: a quarter of 1 % of the physical range
        assert hi < 0.1 and all(lo <= e["ay"].value <= hi for e in out[5:]) and online.counters_["implausible"] > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConstantSignalWarning)
        VehicleIdentifier("paper", training="one-step").fit(turning)  # nothing constant: no warning
    from online_lmn.baselines import SingleTrack
    with pytest.warns(ConstantSignalWarning, match=r"^training data: steer = 0, ay = 0, yaw_rate = 0 on every row: "
                                                   r"the single-track model cannot learn .*; fit on drives where they "
                                                   r"move$"):
        SingleTrack().fit(drive)


def test_json_reports_say_null_where_a_figure_is_undefined(tmp_path, capsys):
    """The NMSE of an output that never varied is undefined (inf here); ``evaluate --json`` wrote it as Python's
    ``Infinity``, and a score of no rows as ``NaN``: tokens that are not JSON, which jq or a browser refuse. Every
    report the commands print or write now has ``null`` there, and parses with a strict parser."""
    from online_lmn import ConstantSignalWarning, simulate

    def strict(text):
        return json.loads(text, parse_constant=lambda token: pytest.fail(f"not JSON: {token}"))
    drive = simulate(300, seed=5, noise=False)
    drive[["steer", "ay", "yaw_rate"]] = 0.0
    write_drive_csv(drive, tmp_path / "straight.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConstantSignalWarning)
        assert main(["fit", str(tmp_path / "straight.csv"), "-o", str(tmp_path / "m.json"), "--training",
                     "one-step"]) == 0
        strict(capsys.readouterr().out)
        assert main(["fit", str(tmp_path / "straight.csv"), "-o", str(tmp_path / "st.json"), "--model",
                     "single-track"]) == 0
        strict(capsys.readouterr().out)
    for mode in ("one-step", "virtual-sensor"):
        assert main(["evaluate", str(tmp_path / "m.json"), str(tmp_path / "straight.csv"), "--mode", mode,
                     "--json"]) == 0
        report = strict(capsys.readouterr().out)
        assert report["outputs"]["ay"]["nmse"] is None and report["outputs"]["ay"]["rmse"] == 0.0
        assert math.isfinite(report["outputs"]["vx"]["nmse"])
    drive["yaw_rate"] = np.nan  # no yaw-rate sensor at all: the online score of that output has no rows
    write_drive_csv(drive, tmp_path / "no_yaw.csv")
    assert main(["evaluate", str(tmp_path / "m.json"), str(tmp_path / "no_yaw.csv"), "--online", "--json"]) == 0
    yaw = strict(capsys.readouterr().out)["outputs"]["yaw_rate"]
    assert yaw == {"rmse": None, "nmse": None, "n": 0, "max_abs": None}


def test_a_dash_for_an_output_is_refused_not_made_a_file(files, tmp_path, capsys, monkeypatch):
    """``--predictions -`` (the Unix habit for standard output) wrote a file named '-' beside the user's data."""
    monkeypatch.chdir(tmp_path)
    model, drive = str(files / "model.json"), str(files / "drive.csv")
    for args, opt in ((["evaluate", model, drive, "--predictions", "-"], "--predictions"),
                      (["fit", drive, "-o", "-"], "-o"), (["simulate", "-n", "5", "-o", "-"], "-o"),
                      (["serve", "--model", model, "--record", "-"], "--record"), (["demo", "--out", "-"], "--out")):
        assert main(args) == 2
        assert f"error: {opt} -: standard output is not one of this command's outputs" in capsys.readouterr().err
    assert not (tmp_path / "-").exists()


# ---------------------------------------------------------------- 10. folders and permissions
def test_outputs_need_an_existing_folder_and_follow_the_umask(files, tmp_path, capsys):
    missing = tmp_path / "no" / "such"
    assert main(["fit", str(files / "drive.csv"), "-o", str(missing / "m.json"), "--training", "one-step"]) == 2
    assert main(["simulate", "-n", "30", "-o", str(missing / "d.csv")]) == 2
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--predictions",
                 str(missing / "p.csv")]) == 2
    assert main(["demo", "--out", str(missing / "demo")]) == 2
    err = capsys.readouterr().err
    assert err.count(f"folder {missing} does not exist") == 4 and err.count("(create it first)") == 4
    assert not (tmp_path / "no").exists()  # nothing created behind the user's back
    old = os.umask(0o022)
    try:
        assert main(["fit", str(files / "drive.csv"), "-o", str(tmp_path / "m.json"), "--training", "one-step"]) == 0
        assert stat.S_IMODE((tmp_path / "m.json").stat().st_mode) == 0o644  # as a CSV or PNG would be
    finally:
        os.umask(old)


# ---------------------------------------------------------------- 13. strict means strict
def test_a_strict_dbc_load_refuses_overlapping_signals(tmp_path):
    p = tmp_path / "overlap.dbc"
    p.write_text('VERSION ""\n\nBU_:\n\nBO_ 100 M: 8 Vector__XXX\n SG_ A : 0|16@1+ (1,0) [0|0] "" Vector__XXX\n'
                 ' SG_ B : 8|16@1+ (1,0) [0|0] "" Vector__XXX\n')
    from online_lmn.exceptions import BusError
    with pytest.raises(BusError, match="overlap.dbc: cannot load DBC strictly.*strict = false"):
        load_dbc(p)
    assert load_dbc(p, strict=False).get_message_by_name("M")


# ---------------------------------------------------------------- wording
def test_error_messages_say_what_and_where(tmp_path):
    df = pd.DataFrame({"t": [0.0, 0.1, 0.2], "slip_fl": [0.0, 0.1, 30.1], "slip_fr": 0.0, "steer": 0.0,
                       "vx": [1.0, float("nan"), 1.0], "ay": 0.0, "yaw_rate": 0.0})
    p = tmp_path / "d.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataValidationError) as err:
        read_drive_csv(p)
    msg = str(err.value)
    assert "row 1 (line 3 of the file)" in msg and "np.float64" not in msg
    with pytest.raises(DataValidationError, match=r"the table has \['t', 'slip_fl'"):
        read_drive_csv(p, columns=("t", "slip_fl", "nope"))


# ---------------------------------------------------------------- 5. implausible units
def test_implausible_units_are_refused_with_the_likely_mix_up(files, tmp_path, capsys):
    import subprocess
    import sys
    df = pd.read_csv(files / "drive.csv")
    wheel_deg = df.copy()
    wheel_deg["steer"] = np.degrees(df["steer"]) * 16.0  # a steering-wheel angle in degrees
    bad = tmp_path / "deg.csv"
    write_drive_csv(wheel_deg, bad)
    assert main(["fit", str(bad), "-o", str(tmp_path / "m.json"), "--training", "one-step"]) == 2
    err = capsys.readouterr().err
    assert "deg.csv: column 'steer', row" in err and "degrees, or the steering-wheel angle" in err
    assert main(["evaluate", str(files / "model.json"), str(bad)]) == 2
    kmh = df.copy()
    kmh["vx"] = df["vx"] * 3.6 * 2  # km/h of a fast drive
    write_drive_csv(kmh, tmp_path / "kmh.csv")
    assert (kmh["vx"] > 120).any()
    assert main(["evaluate", str(files / "model.json"), str(tmp_path / "kmh.csv")]) == 2
    assert "is it km/h" in capsys.readouterr().err
    with pytest.raises(DataValidationError, match="steer"):
        VehicleIdentifier("paper").fit(wheel_deg)  # the Python API refuses it too
    wheel_deg.attrs["allow_implausible"] = True
    VehicleIdentifier("paper", training="one-step").fit(wheel_deg)  # ... unless told
    assert main(["evaluate", str(files / "model.json"), str(bad), "--allow-implausible", "--json"]) == 0
    capsys.readouterr()
    rep = subprocess.run([sys.executable, "-m", "replay", str(bad), "-i", "virtual", "--rate", "0", "-q"],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 2 and "steering-wheel angle" in rep.stderr
    rep = subprocess.run([sys.executable, "-m", "replay", str(bad), "-i", "virtual", "--rate", "0", "-q",
                          "--allow-implausible"], capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    summary = json.loads(rep.stdout)
    clamped = int((np.abs(wheel_deg["steer"]) > 0.65).sum())
    assert summary["values_clamped"] == clamped > 0 and "sent clamped" in rep.stderr


def test_unit_and_sign_mix_ups_within_the_ranges_are_refused_by_the_kinematics(files, tmp_path, capsys, caplog):
    """The ranges catch a unit mix-up only where it leaves them: a town drive in km/h (up to 50), a gentle drive's
    yaw rate in deg/s, ay in g, and a sign convention (SAE J670's y right, Toyota's ACCEL_Y) all passed, and fitted
    a model whose kinematic terms (ay/vx, vx*yaw_rate) and bands then held the virtual sensors to the wrong relation.
    ISO 8855's ay = dvy/dt + vx*yaw_rate says so: in a drive's turns ay is about 1 x vx*yaw_rate (0.84-1.00 over the
    bench's 242 drives), and the yaw rate follows steer*vx, about a wheelbase times the yaw rate (a steering-wheel
    angle in place of the road-wheel angle, or degrees, make that 16 or 57 times as long)."""
    df = pd.read_csv(files / "drive.csv")
    assert online_lmn_schema.kinematic_mixup(df) is None
    cases = {"kmh": (df.assign(vx=df["vx"] * 3.6), "vx in km/h (divide by 3.6)"),
             "mph": (df.assign(vx=df["vx"] / 0.44704), "vx in mph"),
             "g": (df.assign(ay=df["ay"] / 9.80665), "ay in g (multiply by 9.81)"),
             "sae": (df.assign(ay=-df["ay"]), "ay or the yaw rate has the other sign"),
             "steer": (df.assign(steer=-df["steer"]), "the steering angle or the yaw rate has the other sign"),
             "wheel": (df.assign(steer=df["steer"] * 16.0), "the steering-wheel angle, not the road-wheel angle"),
             "deg": (df.assign(steer=np.degrees(df["steer"])), "the steering angle is off (the nearest mix-up: in "
                                                               "degrees (multiply by pi/180))"),
             "slip": (df.assign(slip_fl=-df["slip_fl"], slip_fr=-df["slip_fr"]), "a slip has the other sign")}
    for name, (bad, message) in cases.items():
        plausible = {c: (lo, hi) for c, (lo, hi, _) in online_lmn_schema.PLAUSIBLE.items()}
        assert all(bad[c].between(*plausible[c]).all() for c in ("vx", "ay", "yaw_rate", "steer")), name
        write_drive_csv(bad, tmp_path / f"{name}.csv")
        assert main(["fit", str(tmp_path / f"{name}.csv"), "-o", str(tmp_path / "m.json")]) == 2, name
        err = capsys.readouterr().err
        assert any(f"{name}.csv: {what}" in err for what in ("in its turns ay = ", "its yaw rate follows -steer*vx",
                                                                 "where the yaw rate turns, steer*vx = ",
                                                                 "its slips fall as the car speeds up")), err
        assert message in err and "--allow-implausible" in err, err
    assert main(["evaluate", str(files / "model.json"), str(tmp_path / "sae.csv")]) == 2
    assert "ISO 8855" in capsys.readouterr().err
    with pytest.raises(DataValidationError, match="the nearest mix-up: vx in km/h"):
        VehicleIdentifier("paper").fit(cases["kmh"][0])
    assert main(["evaluate", str(files / "model.json"), str(tmp_path / "kmh.csv"), "--allow-implausible",
                 "--json"]) == 0
    capsys.readouterr()
    straight = df.assign(ay=df["ay"] * 0.0 + 0.01, yaw_rate=df["yaw_rate"] * 0.0 + 1e-3)  # no turn: nothing to tell
    assert online_lmn_schema.kinematic_mixup(straight) is None
    # slips in percent: on this drive beyond the slip range too (up to 2 %), which says so first; the kinematics
    # alone, for a drive gentle enough to stay within it
    percent = df.assign(slip_fl=df["slip_fl"] * 100, slip_fr=df["slip_fr"] * 100)
    assert "the slips look like percent (divide by 100)" in online_lmn_schema.kinematic_mixup(percent)
    steady = df.assign(vx=20.0 + 0.001 * np.arange(len(df)))  # no speeding up or slowing down: nothing to tell
    assert online_lmn_schema.kinematic_mixup(steady.assign(slip_fl=-df["slip_fl"], slip_fr=-df["slip_fr"])) is None
    # convert, where a map's sign is set: the table is written as decoded, with a warning naming the map
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    write_can_log(tmp_path / "d.log", drive_frames(df, LMNCodec()))
    text = load_signal_map("identity").path.read_text().replace('name = "identity"', 'name = "flipped"')
    (tmp_path / "flipped.toml").write_text(text.replace('signal = "AY"\n', 'signal = "AY"\nsign = -1\n'))
    assert main(["convert", str(tmp_path / "d.log"), "--map", str(tmp_path / "flipped.toml"), "-o",
                 str(tmp_path / "d.csv")]) == 0
    err = capsys.readouterr().err
    assert "warning: the drive decoded with the map 'flipped': in its turns ay = -" in err, err
    assert "Check the map's scale, unit and sign of those signals" in err and (tmp_path / "d.csv").exists()
    (tmp_path / "wheel.toml").write_text(text.replace('signal = "STEER"\n', 'signal = "STEER"\nscale = 16.0\n'))
    assert main(["convert", str(tmp_path / "d.log"), "--map", str(tmp_path / "wheel.toml"), "-o",
                 str(tmp_path / "w.csv")]) == 0  # (a steering ratio left out of a car's map)
    assert "the nearest mix-up: the steering-wheel angle" in capsys.readouterr().err
    # serve, where the model came from elsewhere: the live ticks are checked alike, and it is said once
    from online_lmn.canbus.service import IdentifierService
    from online_lmn.online import OnlineIdentifier
    codec = LMNCodec()
    slips = text
    for sig in ("SLIP_FL", "SLIP_FR", "SLIP_RL", "SLIP_RR"):  # (a braking slip, (v - v_wheel) / v as ABS texts have it)
        slips = slips.replace(f'signal = "{sig}"\n', f'signal = "{sig}"\nsign = -1\n')
    (tmp_path / "slips.toml").write_text(slips)
    for name, expect in (("identity", None), (str(tmp_path / "flipped.toml"), "in its turns ay = -"),
                         (str(tmp_path / "slips.toml"), "its slips fall as the car speeds up")):
        service = IdentifierService(OnlineIdentifier(VehicleIdentifier.load(files / "model.json")),
                                    load_signal_map(name), codec.db, codec)
        caplog.clear()
        with caplog.at_level("WARNING", logger="online_lmn.canbus.service"):
            service.process(drive_frames(df, LMNCodec()))
        said = [r.getMessage() for r in caplog.records if "the decoded signals' kinematics" in r.getMessage()]
        if expect is None:
            assert service.stats()["kinematics"] is None and not said
        else:
            assert expect in service.stats()["kinematics"] and len(said) == 1 and "Check the signal map" in said[0]


# ---------------------------------------------------------------- 16. import weight
def test_the_can_side_does_not_load_sklearn_or_matplotlib():
    import subprocess
    import sys
    code = ("import sys, online_lmn.canbus, replay.cli, online_lmn.cli.canopts\n"
            "heavy = [m for m in ('sklearn', 'matplotlib', 'scipy') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "import online_lmn\n"
            "assert online_lmn.VehicleIdentifier.__name__ == 'VehicleIdentifier'  # the lazy names still resolve\n"
            "assert 'simulate' in dir(online_lmn)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        import online_lmn
        online_lmn.nope  # noqa: B018


# ---------------------------------------------------------------- 11. near-miss drive CSVs
def test_near_miss_csvs_are_named_not_misread_as_can_logs(files, tmp_path, capsys):
    from replay import load_source
    df = pd.read_csv(files / "drive.csv")
    df.drop(columns=["steer"]).to_csv(tmp_path / "nosteer.csv", index=False)
    df.to_csv(tmp_path / "semi.csv", index=False, sep=";")
    with pytest.raises(DataValidationError, match=r"nosteer.csv: looks like a drive CSV but misses column\(s\) "
                                                  r"\['steer'\]"):
        load_source(tmp_path / "nosteer.csv")
    with pytest.raises(DataValidationError, match="semi.csv: a ';'-separated table"):
        load_source(tmp_path / "semi.csv")
    assert main(["convert", str(files / "drive.csv"), "-o", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "drive.csv: is a drive CSV (our schema, 10 Hz), not a CAN log" in err and "base 16" not in err


# ---------------------------------------------------------------- 12. cycle timing needs alive counters
def test_cycle_timing_on_a_cars_dbc_is_refused(tmp_path):
    from online_lmn.canbus.adapter import TickAdapter
    from online_lmn.canbus.database import LMNCodec
    dbc = tmp_path / "car.dbc"
    dbc.write_text('VERSION ""\n\nBU_:\n\nBO_ 100 WHEELS: 8 Vector__XXX\n'
                   ' SG_ FL : 0|16@1+ (0.0001,0) [0|0] "" Vector__XXX\n'
                   ' SG_ FR : 16|16@1+ (0.0001,0) [0|0] "" Vector__XXX\n'
                   ' SG_ ST : 32|16@1- (0.001,0) [0|0] "rad" Vector__XXX\n')
    text = ('[signals.slip_fl]\nmessage = "WHEELS"\nsignal = "FL"\n[signals.slip_fr]\nmessage = "WHEELS"\n'
            'signal = "FR"\n[signals.steer]\nmessage = "WHEELS"\nsignal = "ST"\nunit = "rad"\n')
    m = tmp_path / "car.toml"
    m.write_text('[bus]\ntiming = "cycle"\n' + text)
    db = load_dbc(dbc)
    with pytest.raises(ConfigurationError, match=r"car.toml: \[bus\] timing = \"cycle\" needs alive counters, "
                                                 r"but message\(s\) \['WHEELS'\] have none"):
        TickAdapter(load_signal_map(m), db, lambda t: None, codec=LMNCodec())
    m.write_text('[bus]\ntiming = "resample"\n' + text)
    TickAdapter(load_signal_map(m), db, lambda t: None, codec=LMNCodec())  # the right timing for it


# ---------------------------------------------------------------- 6. bus defaults follow python-can
def test_bus_defaults_come_from_python_can_configuration(tmp_path, monkeypatch):
    import argparse

    from online_lmn.cli.canopts import bus_config
    from online_lmn.exceptions import BusError
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc
    monkeypatch.chdir(tmp_path)  # no ./can.ini
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)

    def ns(i=None, c=None):
        return argparse.Namespace(interface=i, channel=c)
    with pytest.raises(BusError, match="no CAN interface: give -i/--interface"):
        bus_config(ns())
    with pytest.raises(BusError, match="unknown CAN interface 'scoketcan' .*python-can's are .*socketcan, "):
        bus_config(ns("scoketcan"))  # a typo: named as such, with the interfaces python-can has
    assert bus_config(ns("udp_multicast")) == ("udp_multicast", "239.74.163.2",
                                               "options and python-can's configuration")
    assert bus_config(ns("virtual", "x")) == ("virtual", "x", "options")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from_env")
    assert bus_config(ns()) == ("virtual", "from_env", "python-can's configuration")
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from_canrc\n")
    monkeypatch.delenv("CAN_INTERFACE")
    monkeypatch.delenv("CAN_CHANNEL")
    assert bus_config(ns()) == ("virtual", "from_canrc", "python-can's configuration")


def test_serve_names_its_bus_and_warns_on_silence(files, tmp_path):
    import signal
    import subprocess
    import sys
    env = {**os.environ, "HOME": str(tmp_path), "CAN_INTERFACE": "virtual", "CAN_CHANNEL": "quiet"}
    proc = subprocess.Popen([sys.executable, "-m", "online_lmn", "serve", "--model", str(files / "model.json"),
                             "--warn-after", "0.5"], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env, cwd=str(tmp_path))
    try:
        ready = proc.stderr.readline()
        assert "serving on virtual channel quiet (from python-can's configuration" in ready, ready
        assert "fresh state; learning vx one-step, ay one-step, yaw_rate both)" in ready, ready  # the default
        warning = proc.stderr.readline()
        assert "no CAN frame received on virtual channel quiet" in warning, warning
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err


def test_serve_resumes_what_was_learned_but_not_the_last_sessions_lags(files, tmp_path):
    """A state saved by the last run of serve (the car's last trip) kept its lag history, and the next run read
    those lags as this tick's measured past, and learned from them: a resumed state starts a new drive."""
    import numpy as np

    from online_lmn import OnlineIdentifier
    from online_lmn.cli.serve import _resumed
    model = VehicleIdentifier.load(files / "model.json")
    learner = OnlineIdentifier(model)
    learner.run(pd.read_csv(files / "drive.csv").iloc[:100])
    learner.save(tmp_path / "state.json")
    resumed, aside = _resumed(tmp_path / "state.json", model, files / "model.json")
    assert aside is None and resumed.lags_.filled == 0 and resumed.counters_ == learner.counters_
    assert np.array_equal(resumed.leaves_.theta_, learner.leaves_.theta_)
    sample = pd.read_csv(files / "drive.csv").iloc[100].to_dict()
    assert resumed.step(sample)["ay"].mode == "warmup"


def test_serve_starts_afresh_beside_a_state_it_cannot_resume_and_keeps_it(files, tmp_path):
    """A corrupt state, or one learned on another model, must not keep the service in the car from starting, nor be
    overwritten: it is renamed aside, named on the first line, and the service saves a state of its own."""
    import signal
    import subprocess
    import sys

    from online_lmn import OnlineIdentifier
    model = VehicleIdentifier.load(files / "model.json")
    changed = VehicleIdentifier.from_dict(model.to_dict())
    changed.networks_["ay"] = changed.networks_["ay"].with_theta(changed.networks_["ay"].theta * 1.01)
    OnlineIdentifier(changed).save(tmp_path / "of_other.json")
    for content, why in (('{"format": "online_lmn.OnlineIdentifier", "vers', "corrupt JSON"),
                         ((tmp_path / "of_other.json").read_text(), "learned on another model")):
        state = tmp_path / "state.json"
        state.write_text(content)
        env = {**os.environ, "HOME": str(tmp_path)}
        proc = subprocess.Popen([sys.executable, "-m", "online_lmn", "serve", "--model", str(files / "model.json"),
                                 "-i", "virtual", "-c", "afresh", "--state", str(state), "--warn-after", "30"],
                                stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=str(tmp_path))
        try:
            warning, ready = proc.stderr.readline(), proc.stderr.readline()
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        aside = sorted(tmp_path.glob("state.unusable-*.json"))
        assert len(aside) == 1 and aside[0].read_text() == content  # kept as it was
        assert why in warning and f"kept as {aside[0]}" in warning, warning
        assert f"fresh state: {state} could not be resumed, kept as {aside[0]};" in ready, ready
        assert OnlineIdentifier.load(state, model).counters_["ticks"] == 0  # its own state, saved on exit
        aside[0].unlink()


# ---------------------------------------------------------------- 7. losses are reported; one stats layout
def test_lost_frames_are_counted_and_convert_reports_as_serve_does(files, tmp_path, capsys):
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    from online_lmn.canbus.service import IdentifierService
    from online_lmn.online import OnlineIdentifier
    df = pd.read_csv(files / "drive.csv").iloc[:60]
    frames = [f for k, f in enumerate(drive_frames(df, LMNCodec())) if k % 7 != 3]  # every 7th frame dropped
    codec = LMNCodec()
    service = IdentifierService(OnlineIdentifier(VehicleIdentifier.load(files / "model.json")),
                                load_signal_map("identity"), codec.db, codec)
    service.process(frames)
    st = service.stats()
    dropped = [k for k in range(180) if k % 7 == 3]
    # a loss shows in the next frame of the same message (3 frames later): the last cycle's has none
    assert st["frames"]["lost"] == sum(1 for k in dropped if k + 3 < 180) == 25
    assert st["ticks"]["incomplete_cycles"] > 0
    log = tmp_path / "d.asc"
    write_can_log(log, frames)
    assert main(["convert", str(log), "-o", str(tmp_path / "d.csv")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["frames"]) == set(st["frames"]) and out["frames"]["lost"] == st["frames"]["lost"]
    assert set(out["ticks"]) == set(st["ticks"])


def test_an_interrupted_log_is_not_glued_convert_says_where_and_split_cuts_it(files, tmp_path, capsys):
    """A log whose frames stop for a while (a logger's dropout: the alive counters jump) or whose time pauses (a
    log cut and joined) converted to one table glued the stretches together, a lag reaching across, without a
    word. Now: an error saying where and why; --split writes each stretch, on the drive's time grid."""
    import can
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    df = pd.read_csv(files / "drive.csv").iloc[:400]
    frames = list(drive_frames(df, LMNCodec()))  # three per cycle
    kept = [f if i < 3 * 300 else can.Message(timestamp=f.timestamp + 100.0, arbitration_id=f.arbitration_id,
                                               data=f.data, is_extended_id=False)
            for i, f in enumerate(frames) if not 150 <= i // 3 < 200 and i // 3 != 250]
    log = write_can_log(tmp_path / "cut.log", kept)
    out = tmp_path / "d.csv"
    assert main(["convert", str(log), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "interrupted 2 times inside, at 14.9-20.1 s (no tick for 5.2 s: frames lost or paused)" in err
    assert "29.9-130.0 s (no tick for 100 s: frames lost or paused)" in err and "convert --split" in err
    assert not out.exists()
    assert main(["convert", str(log), "-o", str(out), "--split"]) == 0  # a stretch under 10 s is not written
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["output"] == [str(tmp_path / f"d.{n}.csv") for n in (1, 2)] and not (tmp_path / "d.3.csv").exists()
    assert report["skipped"] == [{"start": 20.1, "rows": 99}] and "from 20.1 s (99 rows) is shorter" in captured.err
    assert main(["convert", str(log), "-o", str(out), "--split", "--min-duration", "5"]) == 0
    report = json.loads(capsys.readouterr().out)
    parts = [read_drive_csv(tmp_path / f"d.{n}.csv") for n in (1, 2, 3)]
    assert [len(d) for d in parts] == [150, 99, 100] and report["rows"] == 349 and report["skipped"] == []
    assert [d["t"].iloc[0] for d in parts] == [0.0, 20.1, 130.0]  # the first complete tick's time grid
    # within a stretch the rows are the drive's own, cycle 250 (lost whole) a held row of its own
    assert np.allclose(parts[1]["vx"].to_numpy()[:49], df["vx"].to_numpy()[201:250], atol=0.01)
    assert parts[1]["vx"].iloc[49] == parts[1]["vx"].iloc[48]
    assert [it["gap"] for it in report["interruptions"]] == [True, True] and report["ticks"]["gaps"] == 2
    # the stretches train one model together
    assert main(["fit", *(str(tmp_path / f"d.{n}.csv") for n in (1, 2, 3)), "-o", str(tmp_path / "m.json"),
                 "--training", "one-step"]) == 0
    capsys.readouterr()
    assert main(["convert", str(log), "-o", str(out), "--split", "--min-duration", "12"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["skipped"] == [{"start": 20.1, "rows": 99}, {"start": 130.0, "rows": 100}]
    assert "d.2.csv is not one of this conversion's stretches" in captured.err
    assert main(["convert", str(log), "-o", str(out), "--min-duration", "5"]) == 2
    assert "--min-duration is for --split" in capsys.readouterr().err


def test_a_log_of_two_buses_is_not_mixed_convert_asks_which(files, tmp_path, capsys):
    """A log of several buses (candump -l any, a Vector log of two channels) whose messages share ids was decoded
    as one bus, the two interleaved. Now the first channel that carries the map's messages is read and the others
    counted; convert asks which bus to read, and --log-channel (or [bus] channel in the map) says it."""
    import can
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    df = pd.read_csv(files / "drive.csv").iloc[:200]
    other = df.assign(vx=df["vx"] + 5.0)  # the same messages on a second bus, another car's values
    frames = []
    for a, b in zip(drive_frames(df, LMNCodec()), drive_frames(other, LMNCodec())):
        frames += [can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=m.data,
                               is_extended_id=False, channel=ch) for m, ch in ((a, "can0"), (b, "can1"))]
    log = write_can_log(tmp_path / "two.log", frames)
    out = tmp_path / "d.csv"
    assert main(["convert", str(log), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the map's messages are on more than one channel: can0 (600 frames decoded) and can1 (600 frames)" in err
    assert "--log-channel" in err and not out.exists()
    for channel, shift in (("can0", 0.0), ("can1", 5.0)):
        assert main(["convert", str(log), "-o", str(out), "--log-channel", channel]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["rows"] == 200 and report["frames"]["other_channel"] == 600
        assert np.allclose(read_drive_csv(out)["vx"], df["vx"] + shift, atol=0.0026)  # the DBC's resolution
    assert main(["convert", str(log), "-o", str(out), "--log-channel", "can7"]) == 2
    assert "came on channel(s) can0 (600 frames), can1 (600 frames), not on can7" in capsys.readouterr().err
    bad = tmp_path / "m.toml"
    bad.write_text(load_signal_map("identity").path.read_text().replace("[bus]", "[bus]\nchannel = []"))
    with pytest.raises(ConfigurationError, match=r"\[bus\] channel must be a channel as the log names it"):
        load_signal_map(bad)
    bad.write_text(load_signal_map("identity").path.read_text().replace("[bus]", "[bus]\nchannel = 1"))
    assert load_signal_map(bad).channel == "1"


def test_a_drive_csv_with_a_gap_or_in_milliseconds_is_named_so(files, tmp_path):
    df = read_drive_csv(files / "drive.csv")
    gap = df.copy()
    gap.loc[200:, "t"] += 4.0
    write_drive_csv(gap, tmp_path / "gap.csv")
    with pytest.raises(DataValidationError, match=r"row 200 \(line 202 of the file\): a gap of 4.1 s in a 10 Hz drive "
                                                  r"\(time 19.9 -> 24; 1 gap\(s\) in all\).*convert --split"):
        read_drive_csv(tmp_path / "gap.csv")
    ms = df.copy()
    ms["t"] = (ms["t"] * 1000).round()
    write_drive_csv(ms, tmp_path / "ms.csv")
    with pytest.raises(DataValidationError, match="t looks like milliseconds: the schema's t is in seconds .*divide "
                                                  "it by 1000"):
        read_drive_csv(tmp_path / "ms.csv")


# ---------------------------------------------------------------- rough edges
def test_debug_after_the_subcommand_version_help_and_progress(tmp_path, capsys):
    import subprocess
    import sys

    from online_lmn.cli import build_parser
    from online_lmn.simulator import simulate
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["evaluate", str(bad), str(bad)]) == 2  # an error line without --debug
    from online_lmn.exceptions import LMNError
    with pytest.raises(LMNError):
        main(["evaluate", str(bad), str(bad), "--debug"])  # ... and the traceback with it, after the subcommand
    res = subprocess.run([sys.executable, "-m", "replay", "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.startswith("lmn-replay 0.")
    commands = build_parser()._subparsers._group_actions[0].choices
    helps = {name: " ".join(p.format_help().split()) for name, p in commands.items()}  # every one formats (unwrapped)
    assert "70 % train" in helps["demo"] and "80 % of the grip" in helps["simulate"]
    assert not [name for name, text in helps.items() if "%%" in text]
    seen = []
    simulate(2100, seed=1, progress=seen.append)
    assert seen == [0, 1000, 2000]


def test_the_service_reports_status_while_serving(files):
    import threading

    import can

    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    from online_lmn.canbus.service import IdentifierService
    from online_lmn.online import OnlineIdentifier
    codec = LMNCodec()
    service = IdentifierService(OnlineIdentifier(VehicleIdentifier.load(files / "model.json")),
                                load_signal_map("identity"), codec.db, codec)
    lines = []
    with can.Bus(interface="virtual", channel="status", preserve_timestamps=True) as rx, \
            can.Bus(interface="virtual", channel="status") as tx:
        th = threading.Thread(target=service.serve, args=(rx,),
                              kwargs={"max_ticks": 30, "status": lines.append, "status_interval": 0.0})
        th.start()
        for f in drive_frames(pd.read_csv(files / "drive.csv").iloc[:31], LMNCodec()):
            tx.send(f)
        th.join(timeout=30)
    assert lines and lines[-1]["ticks_processed"] >= 1 and "frames" in lines[-1]
    assert set(service.last_modes) == {"vx", "ay", "yaw_rate"}


def test_an_interrupted_demo_leaves_its_folder_as_it_was(tmp_path, monkeypatch, capsys):
    import online_lmn.cli.demo as demo
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("earlier")

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(demo, "offline_section", interrupted)
    assert main(["demo", "--out", str(out)]) == 130
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]  # no partial files, no temporary folder
    assert "nothing was written" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "new")]) == 130
    assert not (tmp_path / "new").exists()  # a folder it made is gone again: as it was (an empty one was left)


def test_the_demo_without_its_extras_says_what_to_install_before_any_work(tmp_path, monkeypatch, capsys):
    """Installed without the ``report`` extra, the demo fitted for three seconds and then ended in an ImportError's
    traceback (exit 1), leaving an empty output folder. It now checks first, names the option that skips each part,
    and writes nothing."""
    import importlib.util

    import online_lmn.cli.demo as demo
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name in ("sklearn", "matplotlib")
                        else real(name, *a))
    monkeypatch.setattr(demo, "offline_section", lambda *a: pytest.fail("the demo started its work"))
    assert main(["demo", "--out", str(tmp_path / "d")]) == 2
    assert ("error: the demo: the MLP baseline needs scikit-learn (or run with --no-mlp); the figures need "
            "matplotlib (or run with --no-figures): pip install 'online-lmn[report]'") in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "d"), "--no-mlp"]) == 2
    assert "the MLP" not in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_timestamp_jitter_can_be_accepted(files, tmp_path, capsys):
    df = pd.read_csv(files / "drive.csv")
    jitter = np.random.default_rng(1).uniform(-0.002, 0.002, len(df))
    df["t"] = df["t"] + jitter  # 2 ms of jitter, as a logger's timestamps have
    write_drive_csv(df, tmp_path / "jit.csv")
    assert main(["fit", str(tmp_path / "jit.csv"), "-o", str(tmp_path / "m.json"), "--training", "one-step"]) == 2
    assert "--time-tolerance" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "jit.csv"), "-o", str(tmp_path / "m.json"), "--training", "one-step",
                 "--time-tolerance", "0.05"]) == 0
    assert main(["evaluate", str(tmp_path / "m.json"), str(tmp_path / "jit.csv"), "--time-tolerance", "0.05"]) == 0
    for bad in ("-0.05", "1", "nan"):  # a share of the period: a negative one would refuse every drive
        assert main(["fit", str(tmp_path / "jit.csv"), "-o", str(tmp_path / "m.json"), "--training", "one-step",
                     "--time-tolerance", bad]) == 2
        assert "the time tolerance (--time-tolerance) is a share of the sample period in [0, 1)" in \
            capsys.readouterr().err


def test_a_bad_fit_option_fails_once_before_any_work_naming_its_option(files, tmp_path, capsys):
    manifest = tmp_path / "fleet.csv"
    manifest.write_text(f"vehicle,drive\nA,{files / 'drive.csv'}\nB,{files / 'drive.csv'}\n")
    out = tmp_path / "fleet"
    # before: every vehicle's fit failed on it in turn, and the fleet wrote its outputs of no model
    assert main(["fleet", str(manifest), "-o", str(out), "--sequential", "--max-leaves", "0"]) == 2
    assert capsys.readouterr().err == "error: --max-leaves must be an integer in [1, inf), got 0\n"
    assert not out.exists()
    assert main(["fit", str(files / "drive.csv"), "-o", str(tmp_path / "m.json"), "--patience=0"]) == 2
    assert capsys.readouterr().err == "error: --patience must be an integer in [1, inf), got 0\n"
    assert main(["evaluate", str(files / "model.json"), str(files / "drive.csv"), "--online",
                 "--forgetting", "1.5"]) == 2
    assert capsys.readouterr().err == "error: --forgetting must be in (0, 1], got 1.5\n"
    with pytest.raises(ConfigurationError, match="^max_leaves must be"):  # the API names its parameter
        VehicleIdentifier(max_leaves=0).check()


def test_output_into_a_pipe_whose_reader_left_ends_quietly(files):
    """`online-lmn evaluate ... | head`: the reader goes, the command ends as a shell expects (141, nothing on stderr),
    not with 'error: [Errno 32] Broken pipe' and a failed flush at exit."""
    import subprocess
    import sys
    read, write = os.pipe()
    proc = subprocess.Popen([sys.executable, "-m", "online_lmn", "evaluate", str(files / "model.json"),
                             str(files / "drive.csv")], stdout=write, stderr=subprocess.PIPE)
    os.close(write)
    os.close(read)  # before the command has written anything: its first print meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and err == ""


def test_a_foreign_replay_package_gets_a_clear_message(tmp_path):
    import subprocess
    import sys
    foreign = tmp_path / "replay"
    foreign.mkdir()
    (foreign / "__init__.py").write_text("VERSION = 'someone else'\n")
    code = "import sys; from lmn_replay import main; sys.exit(main(['--version']))"
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env,
                         cwd=str(tmp_path))
    assert res.returncode == 2 and "is not online_lmn's replay daemon" in res.stderr and "Traceback" not in res.stderr
    ours = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert ours.returncode == 0 and ours.stdout.startswith("lmn-replay")


def test_serve_says_when_another_node_sends_on_its_output_ids(files, caplog):
    """On a car's bus another ECU may already send on 0x6B0 or 0x6B1, our estimate and status ids: what the service
    published collided with it, and the service counted that node's frames as its own echo (``own``, which
    ``udp_multicast`` gives back) without a word. Ours carry an E2E CRC over their data ID, which another node's fail:
    they are counted (``own_id_collisions``) and logged, rate-limited; our own echo is not."""
    import threading

    import can

    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.encode import drive_frames
    from online_lmn.canbus.service import IdentifierService
    from online_lmn.online import OnlineIdentifier
    codec = LMNCodec()
    service = IdentifierService(OnlineIdentifier(VehicleIdentifier.load(files / "model.json")),
                                load_signal_map("identity"), codec.db, codec)
    rng = np.random.default_rng(5)
    ready = threading.Event()
    drive = pd.read_csv(files / "drive.csv").iloc[:30]
    ours = codec.encode("LMN_ESTIMATE", {"VX_EST": 20.0}, 3)  # as udp_multicast echoes what we publish
    with can.Bus(interface="virtual", channel="collide") as rx, can.Bus(interface="virtual", channel="collide") as tx:
        th = threading.Thread(target=service.serve, args=(rx,), kwargs={"max_ticks": 30, "ready": ready.set})
        th.start()
        assert ready.wait(10)
        with caplog.at_level("WARNING", logger="online_lmn.canbus.adapter"):
            for k, f in enumerate(drive_frames(drive, LMNCodec())):
                tx.send(f)
                if k % 3 == 2:  # another ECU's frame on our estimate id every cycle, and our own echo
                    tx.send(can.Message(arbitration_id=0x6B0, data=rng.integers(0, 256, 8, np.uint8).tobytes(),
                                        is_extended_id=False))
                    tx.send(ours)
            th.join(timeout=30)
    assert not th.is_alive()
    frames = service.stats()["frames"]
    assert frames["own"] == 60 and 28 <= frames["own_id_collisions"] <= 30  # (a random CRC checks 1 time in 256)
    assert frames["decoded"] == 90 and frames["rejected_total"] == 0
    lines = [r.getMessage() for r in caplog.records if "own_id_collision" in r.getMessage()]
    assert 1 <= len(lines) <= 2 and "0x6B0, our LMN_ESTIMATE's id, carries another node's frames" in lines[0]
    assert "--frame-id LMN_ESTIMATE=<an id free on this bus>" in lines[0]


def test_serve_warns_when_frames_arrive_but_none_decodes(files, caplog):
    import threading
    import time as _time

    import can

    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.service import IdentifierService
    from online_lmn.online import OnlineIdentifier
    codec = LMNCodec()
    service = IdentifierService(OnlineIdentifier(VehicleIdentifier.load(files / "model.json")),
                                load_signal_map("identity"), codec.db, codec)
    with can.Bus(interface="virtual", channel="undecoded") as rx, \
            can.Bus(interface="virtual", channel="undecoded") as tx:
        th = threading.Thread(target=service.serve, args=(rx,), kwargs={"warn_after": 0.2, "where": "test bus"})
        th.start()
        for k in range(40):  # a car's frames on ids our map does not read
            tx.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        deadline = _time.monotonic() + 10
        while "none decoded" not in caplog.text and _time.monotonic() < deadline:
            _time.sleep(0.05)
        service.stop()
        th.join(timeout=10)
    assert "40 frames received on test bus, none decoded (40 of unknown ids" in caplog.text
