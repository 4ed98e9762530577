"""Cross-process tests: `lmn-replay` and `online-lmn serve` as separate processes over python-can's udp_multicast,
inside a private network namespace with loopback alone (see ../shared/NETWORK.md). Skipped where unshare is not
permitted; never run on the real network."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import online_lmn
from online_lmn.canbus.database import LMNCodec
from online_lmn.canbus.encode import quantised_drive
from conftest import write_can_log

HELPER = Path(__file__).with_name("netns_helper.py")
CHANNEL = "239.74.163.2"
NETNS = ("ip link set lo up && ip link set lo multicast on && ip route add 239.0.0.0/8 dev lo && exec \"$@\"")


def _netns_available():
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False, "unshare or ip not found"
    r = subprocess.run(["unshare", "-n", "bash", "-c", NETNS, "_", "true"], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"cannot make a private network namespace: {r.stderr.strip()[:200]}"
    try:
        import msgpack  # noqa: F401
    except ImportError:
        return False, "udp_multicast needs msgpack (pip install 'python-can[multicast]')"
    return True, ""


_ok, _why = _netns_available()
pytestmark = pytest.mark.skipif(not _ok, reason=_why or "no private network namespace")


def run_phases(tmp_path, phases):
    spec = tmp_path / "spec.json"
    result = tmp_path / "result.json"
    spec.write_text(json.dumps({"phases": phases}))
    subprocess.run(["unshare", "-n", "bash", "-c", NETNS, "_", sys.executable, str(HELPER), str(spec), str(result)],
                   check=True, timeout=600, cwd=str(Path(__file__).resolve().parents[1]))
    return json.loads(result.read_text())


@pytest.fixture(scope="module")
def model_and_data(tmp_path_factory, train_test):
    d = tmp_path_factory.mktemp("mp")
    ident = online_lmn.VehicleIdentifier("extended").fit(train_test[0])
    ident.save(d / "model.json")
    test = train_test[1]
    online_lmn.write_drive_csv(test[["t", "slip_fl", "slip_fr", "steer", "vx", "ay", "yaw_rate"]], d / "test.csv")
    return d, ident, test


def _bus(args=()):
    return ["-i", "udp_multicast", "-c", CHANNEL, *args]


def test_replay_and_serve_processes_over_udp_multicast(tmp_path, model_and_data):
    """At 10x real time: no tick lost, estimates as the in-process online identifier, bit for bit."""
    d, ident, test = model_and_data
    record, stats = tmp_path / "est.csv", tmp_path / "stats.json"
    res = run_phases(tmp_path, [{
        "serve": ["serve", "--model", str(d / "model.json"), *_bus(), "--record", str(record),
                  "--stats-json", str(stats)],
        "replay": [str(d / "test.csv"), *_bus(), "--rate", "10", "-q"],
        "record": str(record), "expect_ticks": len(test)}])[0]
    assert res["serving"], res
    assert res["replay_rc"] == 0 and res["serve_rc"] == 0, res
    summary = json.loads(res["replay_stdout"])
    assert summary["frames_sent"] == 3 * len(test)
    est = pd.read_csv(record)
    assert len(est) == len(test)  # no tick lost
    assert est["counter"].tolist() == [k % 16 for k in range(len(test))]
    assert est["complete"].all()
    ref = online_lmn.OnlineIdentifier(ident).run(quantised_drive(test, LMNCodec()))
    for o in ("vx", "ay", "yaw_rate"):
        np.testing.assert_array_equal(est[o].to_numpy()[2:], ref[o].to_numpy()[2:])
    st = json.loads(stats.read_text())
    assert st["frames"]["decoded"] == 3 * len(test) and st["frames"]["rejected_total"] == 0
    assert st["frames"]["own"] == 2 * len(test)  # udp_multicast echoes our estimate and status frames
    assert st["estimates_published"] == len(test)


def test_serve_saves_state_on_sigterm_and_resumes(tmp_path, model_and_data):
    d, ident, test = model_and_data
    first, second = test.iloc[:300], test.iloc[300:500].reset_index(drop=True)
    online_lmn.write_drive_csv(first, tmp_path / "a.csv")
    online_lmn.write_drive_csv(second, tmp_path / "b.csv")
    state = tmp_path / "state.json"
    phases = []
    for part, n, extra in (("a", 300, ["--learning", "simulation"]), ("b", 200, [])):
        rec = tmp_path / f"est_{part}.csv"
        phases.append({"serve": ["serve", "--model", str(d / "model.json"), *_bus(), "--state", str(state),
                                 "--record", str(rec), "--stats-json", str(tmp_path / f"stats_{part}.json"), *extra],
                       "replay": [str(tmp_path / f"{part}.csv"), *_bus(), "--rate", "20", "-q"],
                       "record": str(rec), "expect_ticks": n})
    res = run_phases(tmp_path, phases)
    assert all(r["serve_rc"] == 0 for r in res), res
    assert "fresh state" in "".join(res[0]["serve_stderr_head"])
    assert "resumed from" in "".join(res[1]["serve_stderr_head"])
    assert json.loads((tmp_path / "stats_a.json").read_text())["identifier"]["ticks"] == 300
    resumed = online_lmn.OnlineIdentifier.load(state, online_lmn.VehicleIdentifier.load(d / "model.json"))
    assert resumed.counters_["ticks"] == 500  # the second run continued the first one's state
    assert resumed.training == "simulation"  # learning for free run (--learning), kept in the state
    # and the resumed run equals one learner run over both parts with a new drive between them: what was learned
    # carries over, the lag history (the last session's) does not (the drive's alive counters restart at the
    # second file, which the adapter accepts as a new first frame after the restart)
    est_b = pd.read_csv(tmp_path / "est_b.csv")
    ref = online_lmn.OnlineIdentifier(ident, training="simulation")
    ref.run(quantised_drive(first, LMNCodec()))
    ref.new_drive()
    ref_run = ref.run(quantised_drive(second, LMNCodec()))
    for o in ("vx", "ay", "yaw_rate"):
        np.testing.assert_array_equal(est_b[o].to_numpy(), ref_run[o].to_numpy())
    assert est_b["ay_mode"].iloc[:ident.max_lag_].eq("warmup").all()


REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real"


@pytest.mark.skipif(not (REAL / "comma2k19_rav4_seg40.log").exists(), reason=f"no real log at {REAL}")
def test_real_log_through_separate_processes(tmp_path, model_and_data):
    """The RAV4 log (its first 8 s, written to a temporary candump file) replayed in real time by one process and
    served with the Toyota map by another: every relevant frame decoded, a tick every 100 ms. (udp_multicast stamps
    frames on receipt, so a car's frames must be replayed at rate 1 for their own timing to hold.)"""
    import can
    d, _, _ = model_and_data
    with can.LogReader(str(REAL / "comma2k19_rav4_seg40.log")) as reader:
        frames = [f for f in reader]
    t0 = frames[0].timestamp
    part = [f for f in frames if f.timestamp - t0 < 8.0]
    log = tmp_path / "rav4_8s.log"
    write_can_log(log, part)
    record, stats = tmp_path / "est.csv", tmp_path / "stats.json"
    res = run_phases(tmp_path, [{
        "serve": ["serve", "--model", str(d / "model.json"), "--map", "toyota_rav4", "--dbc",
                  str(REAL / "toyota_2017.dbc"), *_bus(), "--record", str(record), "--stats-json", str(stats)],
        "replay": [str(log), *_bus(), "--rate", "1", "-q"], "record": str(record), "expect_ticks": 79}])[0]
    assert res["serve_rc"] == 0 and res["replay_rc"] == 0, res
    st = json.loads(stats.read_text())
    relevant = sum(1 for f in part if f.arbitration_id in (0x24, 0x25, 0xAA, 0xB4))
    assert st["frames"]["decoded"] == relevant and st["frames"]["rejected_total"] == 0
    assert 75 <= st["ticks_processed"] <= 81
    est = pd.read_csv(record)
    assert est[["vx", "ay", "yaw_rate"]].iloc[5:].notna().all().all()
