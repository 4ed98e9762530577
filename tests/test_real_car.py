"""The real Toyota RAV4 log of ../shared/real (comma2k19, MIT): conversion, sign conventions, identification,
replay through the service. Skipped with a reason when ../shared/real is absent; nothing of it is copied here."""

import json
import math
import threading
import time
import warnings
from pathlib import Path

import can
import numpy as np
import pytest

import online_lmn
from online_lmn.canbus.convert import convert_messages
from online_lmn.canbus.database import LMNCodec, load_dbc
from online_lmn.canbus.service import IdentifierService
from online_lmn.canbus.signal_map import load_signal_map
from online_lmn.cli import main
from replay import ReplayDaemon

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"
LOG, DBC = REAL / "comma2k19_rav4_seg40.log", REAL / "toyota_2017.dbc"
pytestmark = pytest.mark.skipif(not (LOG.exists() and DBC.exists()),
                                reason=f"the real RAV4 log is not at {REAL} (../shared/real beside the repository)")
RELEVANT = {0x24, 0x25, 0xAA, 0xB4}  # KINEMATICS, STEER_ANGLE_SENSOR, WHEEL_SPEEDS, SPEED


@pytest.fixture(scope="module")
def frames():
    with can.LogReader(str(LOG)) as reader:
        return list(reader)


@pytest.fixture(scope="module")
def rav4(frames):
    smap = load_signal_map("toyota_rav4")
    db = load_dbc(DBC, strict=smap.strict)
    df, stats = convert_messages(frames, smap, db, LMNCodec())
    return df, stats, smap, db


def test_convert_cli_makes_about_600_rows(tmp_path, capsys):
    out = tmp_path / "rav4.csv"
    assert main(["convert", str(LOG), "--dbc", str(DBC), "--map", "toyota_rav4", "-o", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    df = online_lmn.read_drive_csv(out)
    assert 590 <= len(df) <= 605 and report["rows"] == len(df)


def test_every_relevant_frame_is_decoded(frames, rav4):
    _, stats, _, _ = rav4
    n_relevant = sum(1 for f in frames if f.arbitration_id in RELEVANT)
    assert stats["decoded"] == n_relevant and stats["frames"] == len(frames)
    assert sum(v for k, v in stats.items() if k.startswith("rejected_")) == 0
    assert stats["unknown"] == len(frames) - n_relevant


def test_signals_are_si_and_iso_8855(rav4):
    df = rav4[0]
    # the kinematics agree (online_lmn.schema.KinematicCheck), and would catch the slips the other way or in percent
    from online_lmn.schema import kinematic_mixup
    assert kinematic_mixup(df) is None
    assert "a slip has the other sign" in kinematic_mixup(df.assign(slip_fl=-df["slip_fl"], slip_fr=-df["slip_fr"]))
    assert "percent" in kinematic_mixup(df.assign(slip_fl=df["slip_fl"] * 100, slip_fr=df["slip_fr"] * 100))
    assert 8 < df["vx"].min() and df["vx"].max() < 21  # 29-73 km/h
    assert np.abs(df["steer"]).max() < math.radians(5.0) / 16.88 * 1.01 + 1e-9  # |steering wheel| <= 4.5 deg
    # ISO 8855: yaw rate follows the (left-positive) steering, lateral acceleration follows vx * yaw rate
    assert np.corrcoef(df["steer"], df["yaw_rate"])[0, 1] > 0.5
    slope = np.polyfit(df["vx"] * df["yaw_rate"], df["ay"], 1)[0]
    assert 0.5 < slope < 1.5
    assert df["slip_fl"].abs().max() < 0.05


def test_fit_and_evaluate_on_the_real_drive(rav4):
    df = rav4[0]
    n = int(0.7 * len(df))
    for preset in ("paper", "extended"):
        ident = online_lmn.VehicleIdentifier(preset).fit(df.iloc[:n])
        scores = ident.score(df.iloc[n:])
        for out, s in scores.items():
            assert math.isfinite(s["rmse"]) and s["nmse"] < 1.0, (preset, out, s)  # better than the mean
        online = online_lmn.OnlineIdentifier(ident).run(df.iloc[n:])
        assert online[["vx", "ay", "yaw_rate"]].iloc[2:].notna().all().all()


def test_virtual_sensors_on_the_real_drives_are_bounded(rav4):
    """On both real logs (the RAV4 highway drive and the rear-wheel-drive race car's oval), fitted on the first
    70 % and run as virtual sensors on the rest: every estimate stays within 1.5 x the largest measured value
    plus a margin, and the yaw-rate virtual sensor (ay measured) beats the mean. Figures: bench/virtual_sensor.py."""
    race = REAL / "iac_lvms_drive.csv"
    drives = [("rav4", rav4[0], "fwd")] + ([("race", online_lmn.read_drive_csv(race), "rwd")] if race.exists() else [])
    from online_lmn.schema import warn_if_other_axle
    for name, df, drive in drives:
        n = int(0.7 * len(df))
        if name == "race":  # its slips say which axle drives it: the rear (1.9 x the front's under traction)
            with pytest.warns(online_lmn.DriveAxleWarning, match=r"rear slips .* 1\.9 times as much"):
                warn_if_other_axle([df], "fwd")
        with warnings.catch_warnings():
            warnings.simplefilter("error", online_lmn.DriveAxleWarning)  # (the right axle: no warning)
            ident = online_lmn.VehicleIdentifier("extended", drive=drive).fit(df.iloc[:n])
        test = df.iloc[n:]
        scores = ident.score(test, "virtual-sensor")
        for out, s in scores.items():
            y = test[out].abs().max()
            assert s["max_abs"] <= 1.5 * y + 3 * test[out].diff().std(), (name, out, s)
        assert scores["yaw_rate"]["nmse"] < 0.8, (name, scores["yaw_rate"])


def test_the_single_track_fit_finds_the_yaw_rate_sensors_zero(rav4):
    """The RAV4's yaw-rate sensor reads about -0.006 rad/s on a straight road: ``mirror.sensor_zero`` finds it from
    the lateral velocity's balance and the steady steering response. The single-track model's output-error fit
    finds the same zero its own way, and without it misses by about that much: its yaw-rate virtual sensor is then
    three times the error (bench/virtual_sensor.py: 0.0062 against 0.0022 rad/s)."""
    from online_lmn.baselines import SingleTrack
    from online_lmn.mirror import SENSOR_ZERO_SIGNALS, sensor_zero
    df = rav4[0]
    n = int(0.7 * len(df))
    train, test = df.iloc[:n], df.iloc[n:]
    st = SingleTrack().fit(train)
    zero = sensor_zero({c: train[c].to_numpy(float) for c in SENSOR_ZERO_SIGNALS if c in train.columns})
    assert zero["yaw_rate"] < -0.004 and st.offsets_["yaw_rate"] == pytest.approx(zero["yaw_rate"], abs=0.001)
    six = SingleTrack(offsets=False).fit(train)
    assert six.score(test)["yaw_rate"]["rmse"] > 2.0 * st.score(test)["yaw_rate"]["rmse"]


def test_out_of_range_frame_is_rejected(rav4):
    _, _, smap, db = rav4
    ticks = []
    from online_lmn.canbus.adapter import TickAdapter
    adapter = TickAdapter(smap, db, ticks.append)
    kin = db.get_message_by_name("KINEMATICS")
    data = kin.encode({"ACCEL_Y": 0.0, "YAW_RATE": 120.0, "ACCEL_X": 0.0}, strict=False)  # 120 deg/s: implausible
    adapter.on_message_received(can.Message(arbitration_id=kin.frame_id, data=data, is_extended_id=False))
    short = can.Message(arbitration_id=kin.frame_id, data=data[:5], is_extended_id=False)
    adapter.on_message_received(short)
    assert adapter.stats["rejected_range"] == 1 and adapter.stats["rejected_length"] == 1


def test_real_log_replays_through_the_service(frames, rav4, tmp_path):
    df, stats, smap, db = rav4
    ident = online_lmn.VehicleIdentifier("paper").fit(df.iloc[: int(0.7 * len(df))])
    codec = LMNCodec()
    kw = {"interface": "virtual", "channel": "rav4", "preserve_timestamps": True}
    with can.Bus(**kw) as tx, can.Bus(**kw) as rx:
        service = IdentifierService(online_lmn.OnlineIdentifier(ident), smap, db, codec, bus=rx,
                                    record=tmp_path / "est.csv")
        th = threading.Thread(target=service.serve, args=(rx,))
        th.start()
        ReplayDaemon(frames, tx, rate=0).run()
        # stop once the service has taken in every frame and ticked on them (stopping at a tick count instead
        # raced the notifier: the frames after the last cycle's were sometimes still queued, 1 run in 25)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (service.adapter.stats["frames"] < len(frames)
                                               or service.counters["ticks_processed"] < stats["ticks"] - 1):
            time.sleep(0.02)
        service.stop()
        th.join(timeout=30)
        assert not th.is_alive()
    st = service.stats()
    assert st["frames"]["decoded"] == sum(1 for f in frames if f.arbitration_id in RELEVANT)
    assert st["frames"]["rejected_total"] == 0
    assert st["ticks_processed"] >= stats["ticks"] - 1
    assert service.online.counters_["estimates"] > 500


def test_an_all_wheel_drive_map_takes_the_slips_against_the_measured_speed(frames, rav4, tmp_path):
    """An all-wheel-drive car has no undriven axle to take the slips against: ``reference = "vx"`` takes all four
    against the map's measured vx (the newest SPEED frame, within its timeout), so that ``--drive awd`` can be fitted
    from a car's wheel speeds. On the RAV4's log the front slips so taken, less the rear ones, are the shipped map's
    (rear-referenced) front slips to within the speed signal's calibration (it reads 2-3 % above the wheels)."""
    from online_lmn.canbus.decode import FrameDecoder
    from online_lmn.exceptions import ConfigurationError
    shipped, _, smap, db = rav4
    text = smap.path.read_text()
    awd = tmp_path / "awd.toml"
    awd.write_text(text.replace("range = [-1.0, 1.0]\n", 'range = [-1.0, 1.0]\nreference = "vx"\n', 1))
    amap = load_signal_map(awd)
    assert amap.slip.reference == "vx" and amap.provides >= {"slip_fl", "slip_fr", "slip_rl", "slip_rr"}
    df, _ = convert_messages(frames, amap, db, LMNCodec())
    assert len(df) == len(shipped) and df[["slip_rl", "slip_rr"]].notna().all().all()
    front = 0.5 * (df["slip_fl"] + df["slip_fr"]) - 0.5 * (df["slip_rl"] + df["slip_rr"])
    ref = 0.5 * (shipped["slip_fl"] + shipped["slip_fr"])
    slope, _ = np.polyfit(ref, front, 1)  # (v_front - v_rear) / SPEED against / v_rear: SPEED reads ~2.5 % high
    assert np.corrcoef(front, ref)[0, 1] > 0.999 and 0.95 < slope < 1.0 and abs(df["slip_rl"].mean() + 0.02) < 0.005
    online_lmn.VehicleIdentifier("extended", drive="awd", training="one-step").fit(df)  # the four slips read
    # the reference's age: none yet, fresh, then older than the signal's timeout -> the slips are missing
    dec = FrameDecoder(amap, db, LMNCodec())
    wheels, speed = db.get_message_by_name("WHEEL_SPEEDS"), db.get_message_by_name("SPEED")

    def frame(msg, t, **values):
        full = {s.name: 0 for s in msg.signals} | values
        return can.Message(arbitration_id=msg.frame_id, data=msg.encode(full, strict=False), timestamp=t,
                           is_extended_id=False)
    w = {f"WHEEL_SPEED_{k}": 72.0 for k in ("FL", "FR")} | {f"WHEEL_SPEED_{k}": 70.0 for k in ("RL", "RR")}
    assert all(math.isnan(v) for k, v in dec.decode(frame(wheels, 0.0, **w))[1].items() if k.startswith("slip"))
    assert dec.decode(frame(speed, 0.01, SPEED=70.0))[1]["vx"] == pytest.approx(70.0 / 3.6)
    fresh = dec.decode(frame(wheels, 0.02, **w))[1]
    assert fresh["slip_fl"] == pytest.approx(2.0 / 70.0, abs=1e-3) and fresh["slip_rr"] == pytest.approx(0, abs=1e-3)
    late = dec.decode(frame(wheels, 0.01 + dec.timeout["vx"] + 0.01, **w))[1]
    assert all(math.isnan(late[k]) for k in ("slip_fl", "slip_fr", "slip_rl", "slip_rr"))
    # a map without a vx to take them against is refused
    before, after = awd.read_text().split("[signals.vx]")
    (tmp_path / "novx.toml").write_text(before + "[signals.ay]" + after.split("[signals.ay]")[1])  # (no vx table)
    with pytest.raises(ConfigurationError, match="reference = 'vx' takes the slips against the map's vx"):
        load_signal_map(tmp_path / "novx.toml")
