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
