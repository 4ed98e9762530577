import json
import signal
import subprocess
import sys
import time

import can
import pytest

import online_lmn
from online_lmn import DataValidationError
from online_lmn.canbus.database import LMNCodec
from online_lmn.canbus.encode import drive_frames
from replay import ReplayDaemon, load_source
from conftest import write_can_log


@pytest.fixture(scope="module")
def frames(default_df):
    return list(drive_frames(default_df.iloc[:50], LMNCodec()))


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log", ".csv", ".trc", ".log.gz", ".asc.gz"])
def test_replay_reads_every_python_can_log_format(tmp_path, frames, suffix):
    path = tmp_path / f"drive{suffix}"
    write_can_log(path, frames)  # python-can's own writers
    back = load_source(path)
    assert len(back) == len(frames)
    assert [m.arbitration_id for m in back] == [f.arbitration_id for f in frames]
    assert [bytes(m.data) for m in back] == [bytes(f.data) for f in frames]


def test_replay_encodes_a_drive_csv(tmp_path, default_df):
    path = tmp_path / "drive.csv"
    online_lmn.write_drive_csv(default_df.iloc[:20], path)
    back = load_source(path)
    assert len(back) == 60 and {m.arbitration_id for m in back} == {0x6A0, 0x6A1, 0x6A2}
    codec = LMNCodec()
    assert all(codec.crc_ok(codec.by_frame_id[m.arbitration_id], m.data) for m in back)


def test_corrupt_source_is_a_clear_error(tmp_path, frames):
    p = tmp_path / "broken.blf"
    p.write_bytes(b"not a blf file at all")
    with pytest.raises(DataValidationError, match="broken.blf: cannot read CAN log before its first frame"):
        load_source(p)
    # a malformed line inside a candump log: the error says after which frame the reader stopped
    log = write_can_log(tmp_path / "drive.log", frames)
    lines = log.read_text().splitlines(keepends=True)
    log.write_text("".join(lines[:7]) + "(1.5) can0 12#ZZ extra\n" + "".join(lines[7:]))
    with pytest.raises(DataValidationError, match=rf"drive.log: cannot read CAN log after frame 7 "
                                                  rf"\(timestamp {frames[6].timestamp}\): ValueError"):
        load_source(log)
    with pytest.raises(DataValidationError, match="no such file"):
        load_source(tmp_path / "nope.asc")


def test_a_log_cut_off_mid_line_gives_every_frame_before_it(tmp_path, frames, caplog):
    """A recording cut off mid-write (its last line incomplete) is read up to that line, with a warning; the same
    line inside the file is an error (above)."""
    log = write_can_log(tmp_path / "drive.log", frames)
    text = log.read_text()
    cut = text.rstrip("\n").rfind("\n") + 1  # the start of the last line
    for keep in (3, 20):  # inside its timestamp, inside its id ("(4.902000) vcan0 6A")
        log.write_text(text[:cut + keep])
        with caplog.at_level("WARNING"):
            back = load_source(log)
        assert [bytes(m.data) for m in back] == [bytes(f.data) for f in frames[:-1]]
        assert "its last line is incomplete" in caplog.text and f"after frame {len(frames) - 1}" in caplog.text
        caplog.clear()


def test_pacing_follows_rate_without_drift(frames, monkeypatch):
    """MessageSync sleeps towards absolute targets: at rate 10, 5 s of drive take 0.5 s (sleep patched)."""
    clock = {"t": 0.0}
    monkeypatch.setattr(time, "perf_counter", lambda: clock["t"])
    monkeypatch.setattr(time, "sleep", lambda s: clock.__setitem__("t", clock["t"] + s))
    with can.Bus(interface="virtual", channel="pace") as bus:
        summary = ReplayDaemon(frames, bus, rate=10.0).run()
    span = frames[-1].timestamp - frames[0].timestamp
    assert summary["frames_sent"] == len(frames)
    assert summary["duration_s"] == pytest.approx(span / 10.0, abs=1e-3)
    assert summary["worst_lateness_s"] < 1e-3


def test_loop_repeats_with_increasing_time(frames):
    with can.Bus(interface="virtual", channel="loop") as tx, can.Bus(interface="virtual", channel="loop",
                                                                        preserve_timestamps=True) as rx:
        daemon = ReplayDaemon(frames, tx, rate=0, loop=True)
        sent = []
        tx_send = tx.send

        def send(msg, timeout=None):
            tx_send(msg)
            sent.append(msg.timestamp)
            if len(sent) >= 3 * len(frames):
                daemon.stop()
        tx.send = send
        daemon.run()
        assert daemon.loops >= 2 and all(b >= a for a, b in zip(sent, sent[1:]))
        assert rx.recv(0.1) is not None


def _laps(frames, smap, codec, laps: int):
    """The receiver's ticks of ``laps`` laps of ``lmn-replay --loop`` over a virtual bus (timestamps kept)."""
    from online_lmn.canbus.adapter import TickAdapter
    ticks = []
    adapter = TickAdapter(smap, codec.db, ticks.append, codec=codec)
    with can.Bus(interface="virtual", channel="laps", preserve_timestamps=True) as tx, \
            can.Bus(interface="virtual", channel="laps") as rx:
        daemon = ReplayDaemon(frames, tx, rate=0, loop=True)
        tx_send = tx.send

        def send(msg, timeout=None):
            tx_send(msg)
            adapter.on_message_received(rx.recv(1.0))
            if daemon.sent + 1 >= laps * len(frames):
                daemon.stop()
        tx.send = send
        daemon.run()
    adapter.finish()
    return ticks, adapter.stats


def test_a_loop_lap_is_a_drive_of_its_own_to_the_receiver(default_df):
    """``--loop`` sent the next lap 100 ms after the last: a drive CSV of 32 rows (a multiple of 16) stepped its alive
    counters on from 15 to 0, and a car's log is timed, so the receiver read the drive's end and its start as two
    consecutive ticks and its lag history reached across. The laps are LOOP_PAUSE apart now: a gap each."""
    from online_lmn.canbus.signal_map import load_signal_map
    from replay.daemon import LOOP_PAUSE
    codec = LMNCodec()
    frames = list(drive_frames(default_df.iloc[:32], codec))
    resampled = load_signal_map("identity")
    resampled.timing = "resample"
    for smap in (load_signal_map("identity"), resampled):
        ticks, stats = _laps(frames, smap, codec, 3)
        assert len(ticks) == 96 and [t.index for t in ticks if t.gap] == [32, 64], smap.timing
        assert ticks[32].t - ticks[31].t > LOOP_PAUSE and stats["rejected_counter"] == 0


def test_lmn_replay_cli_runs_and_stops_on_sigterm(tmp_path, default_df):
    path = tmp_path / "drive.csv"
    online_lmn.write_drive_csv(default_df.iloc[:30], path)
    done = subprocess.run([sys.executable, "-m", "replay", str(path), "-i", "virtual", "-c", "x", "--rate", "0",
                           "-q"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["frames_sent"] == 90
    proc = subprocess.Popen([sys.executable, "-m", "replay", str(path), "-i", "virtual", "-c", "x", "--loop",
                             "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = proc.stderr.readline()  # the readiness line, printed once the handlers exist and the bus is open
    assert ready.startswith("replaying 90 frames"), ready
    time.sleep(0.3)  # some frames go out
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["frames_sent"] > 0 and summary["worst_lateness_s"] < 0.5
    bad = subprocess.run([sys.executable, "-m", "replay", str(tmp_path / "missing.asc"), "-i", "virtual"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("error:") and "missing.asc" in bad.stderr


@pytest.mark.parametrize("extra, message", [
    (["--rate", "-1"], "argument --rate: a finite number >= 0"),
    (["--rate", "nan"], "argument --rate: a finite number >= 0"),
    (["--rate", "inf"], "argument --rate: a finite number >= 0"),
    (["--rate", "fast"], "argument --rate: a number, got 'fast'"),
    (["-b", "-500000"], "argument -b/--bitrate: a positive number of bit/s"),
])
def test_lmn_replay_refuses_a_bad_rate_or_bitrate_before_anything_is_sent(tmp_path, default_df, capsys, extra,
                                                                         message):
    """Before, ``--rate -1`` (or nan, inf) loaded the source and opened the bus, then ended in a traceback (exit 1)
    from the daemon's own check."""
    from replay.cli import main
    path = tmp_path / "drive.csv"
    online_lmn.write_drive_csv(default_df.iloc[:20], path)
    with pytest.raises(SystemExit) as stop:
        main([str(path), "-i", "virtual", "-c", "rate", *extra])
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_lmn_replay_refuses_options_that_would_change_nothing(tmp_path, default_df, frames, capsys):
    """A frame id for a message that is not ours was dropped without a word (its frames went out at the DBC's ids),
    and so were ``--frame-id``, ``--dbc``, ``--map`` and ``--allow-implausible`` given with a CAN log, which is sent
    as recorded; an id beyond 11 bits went out as a standard frame no CAN controller sends. All are errors now."""
    from replay.cli import main
    drive = tmp_path / "drive.csv"
    online_lmn.write_drive_csv(default_df.iloc[:20], drive)
    log = write_can_log(tmp_path / "drive.asc", frames)
    for args, message in [
        ([str(drive), "--frame-id", "WheelSlip=0x100"], "frame ids given for ['WheelSlip'], which are not "
                                                         "online_lmn's messages (LMN_WHEEL_SLIP, "),
        ([str(drive), "--frame-id", "LMN_WHEEL_SLIP=0x900"], "frame ids {'LMN_WHEEL_SLIP': '0x900'}: online_lmn's "
                                                              "messages are standard CAN frames"),
        ([str(log), "--frame-id", "LMN_WHEEL_SLIP=0x100"], f"--frame-id: {log} is a CAN log, replayed as recorded; "
                                                            "it applies to a drive CSV"),
        ([str(log), "--map", "toyota_rav4", "--allow-implausible"], "--map, --allow-implausible: "),
    ]:
        assert main([*args, "-i", "virtual", "-c", "opts", "-q"]) == 2
        assert message in capsys.readouterr().err
    # what is ours is moved; a map's ids for the car's own messages are not ours to send, and not an error
    with can.Bus(interface="virtual", channel="opts") as rx:
        assert main([str(drive), "--frame-id", "LMN_WHEEL_SLIP=0x100", "--map", "toyota_rav4", "-i", "virtual",
                     "-c", "opts", "--rate", "0", "-q"]) == 0
        ids = {m.arbitration_id for m in iter(lambda: rx.recv(0.05), None)}
    assert ids == {0x100, 0x6A1, 0x6A2}


def test_a_log_with_no_frame_or_a_folder_is_a_clear_error(tmp_path, capsys):
    """Before, an empty log or one of text no line of which is a frame was "replayed" (0 frames sent, exit 0), and
    ``convert`` said no tick had every signal; a folder got python-can's 'No read support for unknown log format'."""
    from online_lmn.cli import main as lmn
    from replay.cli import main
    empty, junk = tmp_path / "empty.asc", tmp_path / "junk.asc"
    empty.write_bytes(b"")
    junk.write_text("this is not\na CAN log\n")
    for path in (empty, junk):
        with pytest.raises(DataValidationError, match=f"{path.name}: python-can's reader found no CAN frame in it"):
            load_source(path)
        assert main([str(path), "-i", "virtual", "-c", "none", "-q"]) == 2
        assert lmn(["convert", str(path), "-o", str(tmp_path / "out.csv")]) == 2
        err = capsys.readouterr().err
        assert err.count("found no CAN frame in it") == 2, err
    assert main([str(tmp_path), "-i", "virtual", "-c", "none", "-q"]) == 2
    assert f"{tmp_path}: a folder, not a CAN log" in capsys.readouterr().err
    assert not (tmp_path / "out.csv").exists()


def test_a_drive_csv_with_a_bom_replays_and_one_without_rear_slips_says_what_it_sends(tmp_path, default_df, capsys):
    """A spreadsheet's "CSV UTF-8" export starts with a byte-order mark: ``fit`` read such a drive, ``lmn-replay``
    refused it ("misses column(s) ['t']"). And a drive without the rear slips is sent with them not available (the
    slip frame carries four; they went out as 0, which a rear-wheel-drive model read as measured): the replay says
    so."""
    from replay.cli import main
    front = default_df.iloc[:20].drop(columns=[c for c in ("slip_rl", "slip_rr") if c in default_df.columns])
    path = tmp_path / "excel.csv"
    front.to_csv(path, index=False, encoding="utf-8-sig")
    assert path.read_bytes().startswith(b"\xef\xbb\xbft,")
    assert len(load_source(path)) == 60
    assert main([str(path), "-i", "virtual", "-c", "bom", "--rate", "0", "-q"]) == 0
    err = capsys.readouterr().err
    assert "excel.csv has no slip_rl or slip_rr: LMN_WHEEL_SLIP sends them as not available (SNA)" in err
    online_lmn.write_drive_csv(online_lmn.simulate(20, seed=2, params="rwd"), tmp_path / "rwd.csv")
    assert main([str(tmp_path / "rwd.csv"), "-i", "virtual", "-c", "bom", "--rate", "0", "-q"]) == 0
    assert "has no slip" not in capsys.readouterr().err


def test_a_log_of_several_buses_replayed_on_one_is_said_so(tmp_path, frames, capsys, default_df):
    from replay.cli import main
    two = [can.Message(timestamp=f.timestamp, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False,
                       channel=f"can{k % 2}") for k, f in enumerate(frames[:30])]
    log = tmp_path / "two.log"
    with can.Logger(str(log)) as writer:
        for f in two:
            writer.on_message_received(f)
    assert main([str(log), "-i", "virtual", "-c", "two", "--rate", "0", "-q"]) == 0
    assert "two.log holds frames of 2 channels (can0, can1), all sent on this one bus" in capsys.readouterr().err
    with can.Bus(interface="virtual", channel="two1", receive_own_messages=False) as rx:
        assert main([str(log), "-i", "virtual", "-c", "two1", "--rate", "0", "-q", "--log-channel", "can1"]) == 0
        got = [rx.recv(1.0) for _ in range(15)]
        assert rx.recv(0.2) is None  # the other channel's 15 frames were not sent
    assert [bytes(m.data) for m in got] == [bytes(f.data) for f in two[1::2]]
    assert "channels" not in capsys.readouterr().err
    assert main([str(log), "-i", "virtual", "-c", "two", "--rate", "0", "-q", "--log-channel", "can3"]) == 2
    err = capsys.readouterr().err
    assert "--log-channel can3: " in err and "no frame of that channel (its channels: can0, can1)" in err
    online_lmn.write_drive_csv(default_df.iloc[:20], tmp_path / "d.csv")  # one bus: refused before it is encoded
    assert main([str(tmp_path / "d.csv"), "-i", "virtual", "-c", "two", "--log-channel", "can0", "-q"]) == 2
    assert "is a drive CSV, encoded for one bus" in capsys.readouterr().err
    one = tmp_path / "one.log"
    with can.Logger(str(one)) as writer:
        for f in frames[:30]:
            writer.on_message_received(f)
    assert main([str(one), "-i", "virtual", "-c", "two", "--rate", "0", "-q"]) == 0
    assert "channels" not in capsys.readouterr().err
