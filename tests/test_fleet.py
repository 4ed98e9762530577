"""The fleet on a real Dask cluster: equal to a sequential run bit for bit, robust to bad drives, reachable through
a scheduler started by hand, CAN logs in the manifest."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import online_lmn
from online_lmn import ConfigurationError, DataValidationError
from online_lmn.canbus.database import LMNCodec
from online_lmn.canbus.encode import drive_frames
from online_lmn.cli import main
from online_lmn.fleet import SCORE_COLUMNS, read_manifest, run, simulated_fleet
from conftest import write_can_log

distributed = pytest.importorskip("distributed")

FAST = {"regressors": "paper", "training": "one-step"}


@pytest.fixture(scope="module")
def client():
    """A real cluster: two worker processes (no dashboard, loopback only), as ``online-lmn fleet`` starts it."""
    from online_lmn.fleet import local_cluster
    with local_cluster(2) as cluster, distributed.Client(cluster) as c:
        yield c


def test_the_local_cluster_workers_get_the_fleet_settings(client):
    def probe():
        import os

        import dask
        return dask.config.get("distributed.worker.profile.enabled"), "MALLOC_TRIM_THRESHOLD_" in os.environ, \
            os.environ.get("OPENBLAS_NUM_THREADS")
    assert set(client.run(probe).values()) == {(False, False, "1")}


@pytest.fixture(scope="module")
def fleet_data(tmp_path_factory):
    """Three cars of one platform, three 500-row drives each; car001's test drive is a CAN log (our DBC)."""
    folder = tmp_path_factory.mktemp("fleet")
    manifest = simulated_fleet(folder, n_vehicles=3, n_drives=3, n_rows=500, seed=1)
    csv = folder / "car001_drive2.csv"
    log = folder / "car001_drive2.log"
    write_can_log(log, drive_frames(pd.read_csv(csv), LMNCodec()))
    text = manifest.read_text().replace("car001,car001_drive2.csv", "car001,car001_drive2.log")
    manifest.write_text(text)
    return manifest


def _files(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted((out / "models").glob("*.json"))} | \
        {"scores.csv": (out / "scores.csv").read_bytes()}


def test_fleet_on_a_cluster_equals_a_sequential_run_bit_for_bit(client, fleet_data, tmp_path):
    options = {"regressors": "extended", "training": "simulation"}  # output-error training: scipy on the workers
    par = run(fleet_data, tmp_path / "dask", client, options=options)
    seq = run(fleet_data, tmp_path / "seq", options=options, sequential=True)
    assert list(par.columns) == SCORE_COLUMNS
    pd.testing.assert_frame_equal(par, seq, check_exact=True)
    assert _files(tmp_path / "dask") == _files(tmp_path / "seq")  # models and scores, byte for byte
    assert len(par) == 3 * 3 * 4  # 3 vehicles x 1 test drive x 3 outputs x 4 modes
    assert set(par["mode"]) == {"one-step", "virtual-sensor", "virtual-sensor-10s", "online"}
    assert (par["n"] > 400).all()
    assert "car001_drive2.log" in set(par["drive"])  # the CAN log was decoded and scored
    report = json.loads((tmp_path / "dask" / "fleet.json").read_text())
    assert report["cluster"]["engine"] == "dask" and report["cluster"]["workers"] == 2
    assert report["n_fitted"] == 3 and report["failures"] == []
    assert len({v["worker_pid"] for v in report["vehicles"].values()} - {os.getpid()}) >= 1
    assert len(report["peak_rss_mib_per_worker"]) >= 1
    assert all(v > 50 for v in report["peak_rss_mib_per_worker"].values())
    assert (tmp_path / "dask" / "fleet.png").stat().st_size > 10_000
    model = json.loads((tmp_path / "dask" / "models" / "car000.json").read_text())
    assert model["format"] == "online_lmn.VehicleIdentifier" and model["n_drives"] == 2


def test_a_fresh_process_fits_on_one_blas_thread_from_its_first_vehicle():
    """numpy and scipy load an OpenBLAS each; the limit must reach scipy's even where nothing has imported scipy
    yet (the first vehicle of a fresh process; this test process has long imported it)."""
    code = ("import online_lmn.fleet as f\nfrom threadpoolctl import threadpool_info\n"
            "with f.one_blas_thread():\n    import scipy.optimize\n"
            "    print(sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}),"
            " len([i for i in threadpool_info() if i['user_api'] == 'blas']))\n")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, check=True)
    threads, libraries = out.stdout.split("] ")
    assert threads + "]" == "[1]" and int(libraries) >= 2, out.stdout


def test_a_corrupt_log_and_a_missing_file_are_reported_and_the_rest_is_scored(client, fleet_data, tmp_path,
                                                                            capsys):
    folder = fleet_data.parent
    (tmp_path / "corrupt.blf").write_bytes(b"garbage")
    rows = ["vehicle,drive,role"]
    for car in ("car000", "car001", "car002"):
        test = "car001_drive2.log" if car == "car001" else f"{car}_drive2.csv"
        rows += [f"{car},{folder / f'{car}_drive0.csv'},train", f"{car},{folder / f'{car}_drive1.csv'},train",
                 f"{car},{folder / test},test"]
    rows.insert(2, f"car000,{tmp_path / 'corrupt.blf'},train")
    rows.append(f"car002,{tmp_path / 'gone.csv'},train")
    manifest = tmp_path / "manifest.csv"
    manifest.write_text("\n".join(rows) + "\n")
    scores = run(manifest, tmp_path / "out", client, options=FAST)
    report = json.loads((tmp_path / "out" / "fleet.json").read_text())
    failed = {Path(f["path"]).name: f for f in report["failures"]}
    assert set(failed) == {"corrupt.blf", "gone.csv"}
    assert "cannot read CAN log" in failed["corrupt.blf"]["reason"]
    assert "no such file" in failed["gone.csv"]["reason"]
    err = capsys.readouterr().err
    assert "corrupt.blf" in err and "gone.csv" in err
    assert report["n_fitted"] == 3  # car000 and car002 fitted on their readable drives
    assert [Path(d).name for d in report["vehicles"]["car000"]["train"]] == ["car000_drive0.csv",
                                                                          "car000_drive1.csv"]
    assert sorted(set(scores["vehicle"])) == ["car000", "car001", "car002"]


def test_a_vehicle_without_a_readable_train_drive_fails_alone(tmp_path, fleet_data):
    folder = fleet_data.parent
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"vehicle,drive\nlost,{tmp_path / 'nothing.csv'}\nlost,{folder / 'car000_drive2.csv'}\n"
                        f"car000,{folder / 'car000_drive0.csv'}\ncar000,{folder / 'car000_drive2.csv'}\n"
                        f"single,{folder / 'car001_drive0.csv'}\n")
    scores = run(manifest, tmp_path / "out", options=FAST, sequential=True, figure=False)
    report = json.loads((tmp_path / "out" / "fleet.json").read_text())
    assert report["vehicles"]["lost"]["status"] == "failed" and report["vehicles"]["car000"]["status"] == "fitted"
    assert set(scores["vehicle"]) == {"car000"} and not (tmp_path / "out" / "models" / "lost.json").exists()
    why = {f["vehicle"]: f["reason"] for f in report["failures"] if f["stage"] == "fit"}
    assert why["lost"].startswith("none of its train drives could be read")
    assert why["single"].startswith("the manifest gives it no train drive") and "role train" in why["single"]


def test_a_fits_warnings_reach_the_fleet_report(tmp_path, fleet_data, capsys):
    """A warning of a vehicle's fit (here: a rear-wheel-drive car fitted with the front-wheel-drive default, whose
    model reads its undriven slips) went to the worker's stderr, which no one reads on a cluster: it is in
    ``fleet.json`` now, per vehicle and in a list of all, and on the command's stderr."""
    folder = fleet_data.parent
    for k in range(2):
        online_lmn.simulate(600, seed=7 + k, params="rwd").to_csv(tmp_path / f"rwd{k}.csv", index=False)
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"vehicle,drive\nrwd,{tmp_path / 'rwd0.csv'}\nrwd,{tmp_path / 'rwd1.csv'}\n"
                        f"car000,{folder / 'car000_drive0.csv'}\ncar000,{folder / 'car000_drive2.csv'}\n")
    run(manifest, tmp_path / "out", options=FAST, sequential=True, figure=False)
    report = json.loads((tmp_path / "out" / "fleet.json").read_text())
    (w,) = report["warnings"]
    assert w["vehicle"] == "rwd" and w["stage"] == "fit" and w["warning"] == "DriveAxleWarning"
    assert "is it a rear-wheel-drive car (--drive rwd" in w["message"]
    assert report["vehicles"]["rwd"]["warnings"] == [w["message"]] and report["vehicles"]["car000"]["warnings"] == []
    assert report["vehicles"]["rwd"]["status"] == "fitted"  # (a warning: the fit goes on)
    assert "fleet: rwd: fit: warning: " in capsys.readouterr().err


def test_an_interrupted_log_is_its_stretches_each_a_drive(tmp_path, fleet_data, capsys):
    """A CAN log with a dropout inside was one drive glued across it; the fleet now takes its stretches (of 10 s
    or more) as drives: all of a train drive's train, a test drive's are scored one by one."""
    folder = fleet_data.parent
    frames = list(drive_frames(pd.read_csv(folder / "car000_drive2.csv"), LMNCodec()))  # 500 cycles, 3 frames each
    write_can_log(tmp_path / "cut.log", [f for i, f in enumerate(frames) if not 200 <= i // 3 < 230])
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"vehicle,drive,role\ncar000,{folder / 'car000_drive0.csv'},train\n"
                        f"car000,{folder / 'car000_drive1.csv'},train\ncar000,{tmp_path / 'cut.log'},test\n")
    scores = run(manifest, tmp_path / "out", options=FAST, sequential=True, figure=False)
    report = json.loads((tmp_path / "out" / "fleet.json").read_text())
    cut = str(tmp_path / "cut.log")
    assert report["failures"] == [] and report["vehicles"]["car000"]["status"] == "fitted"
    assert set(scores["drive"]) == {f"{cut}.1", f"{cut}.2"}
    n = scores[scores["mode"] == "one-step"].groupby("drive")["n"].max()
    assert n[f"{cut}.1"] < 200 < n[f"{cut}.1"] + 10 and 250 < n[f"{cut}.2"] < 270  # 200 and 269 rows, less warm-up
    (c,) = report["split_drives"]
    assert c["vehicle"] == "car000" and c["stretches"] == 2 and c["too_short"] == 0 and c["interruptions"][0]["gap"]
    assert "cut.log is interrupted 1 time(s) inside" in capsys.readouterr().err


def test_bad_online_options_are_refused_before_any_vehicle_is_fitted(tmp_path, fleet_data, capsys):
    for online, match in (({"reset_factor": 0.5}, r"reset_factor must be in \[1, inf\), got 0.5"),
                          ({"forgeting": 0.99}, "invalid parameter 'forgeting' for OnlineIdentifier")):
        with pytest.raises(ConfigurationError, match=match):
            run(fleet_data, tmp_path / "out", options=FAST, online_options=online, sequential=True, figure=False)
        assert not (tmp_path / "out").exists()
    assert main(["fleet", str(fleet_data), "-o", str(tmp_path / "o"), "--sequential", "--reset-factor", "0.5"]) == 2
    assert "error: --reset-factor must be in [1, inf), got 0.5" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_manifest_roles_and_errors(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("vehicle,drive\na,1.csv\na,2.csv\na,3.csv\nb,4.csv\n")
    roles = [(e.vehicle, e.drive, e.role) for e in read_manifest(m)]
    assert roles == [("a", "1.csv", "train"), ("a", "2.csv", "train"), ("a", "3.csv", "test"), ("b", "4.csv", "test")]
    assert read_manifest(m)[0].path == str(tmp_path / "1.csv")  # relative to the manifest
    m.write_text("vehicle,drive,role\na,1.csv,test\na,2.csv,\na,3.csv,\n")
    assert [e.role for e in read_manifest(m)] == ["test", "train", "train"]
    for text, match in (("car,drive\na,1.csv\n", "misses column"), ("vehicle,drive,role\na,1.csv,tst\n", "line 2"),
                        ("vehicle,drive\n", "no drives"), ("vehicle,drive,speed\na,1.csv,3\n", "unknown"),
                        ("vehicle,drive\na,1.csv\na,1.csv\n", "repeats line 2")):
        m.write_text(text)
        with pytest.raises(DataValidationError, match=match):
            read_manifest(m)
    assert main(["fleet", str(tmp_path / "none.csv"), "-o", str(tmp_path / "o"), "--sequential"]) == 2


def test_cli_against_a_scheduler_and_worker_started_as_processes(tmp_path, fleet_data):
    """``dask scheduler`` and ``dask worker`` started by hand (as the README shows), on 127.0.0.1 only."""
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched = subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                     "--scheduler-file", str(sched_file)], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    worker = None
    try:
        for _ in range(200):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1",
                                   "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with distributed.Client(address, timeout=30) as c:
            c.wait_for_workers(1, timeout=60)
        out = tmp_path / "out"
        res = subprocess.run([sys.executable, "-m", "online_lmn.cli", "fleet", str(fleet_data), "-o", str(out),
                              "--scheduler", address, "--regressors", "paper", "--training", "one-step",
                              "--no-figure"], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["vehicles"] == 3 and summary["fitted"] == 3 and summary["failures"] == 0
        report = json.loads((out / "fleet.json").read_text())
        assert report["cluster"] == {"engine": "dask", "scheduler": address, "workers": 1}
        seq = run(fleet_data, tmp_path / "seq", options=FAST, sequential=True, figure=False)
        assert (out / "scores.csv").read_bytes() == (tmp_path / "seq" / "scores.csv").read_bytes()
        assert len(seq) == 36  # 3 vehicles x 3 outputs x 4 modes
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_gzipped_drive_csvs_and_python_can_csv_logs_are_told_apart(tmp_path):
    simulated_fleet(tmp_path, n_vehicles=1, n_drives=3, n_rows=300, seed=9)
    pd.read_csv(tmp_path / "car000_drive1.csv").to_csv(tmp_path / "car000_drive1.csv.gz", index=False)
    write_can_log(tmp_path / "car000_drive2_can.csv",  # python-can's CSV log format
                  drive_frames(pd.read_csv(tmp_path / "car000_drive2.csv"), LMNCodec()))
    m = tmp_path / "m.csv"
    m.write_text("vehicle,drive\ncar000,car000_drive0.csv\ncar000,car000_drive1.csv.gz\ncar000,car000_drive2_can.csv\n")
    scores = run(m, tmp_path / "out", options=FAST, sequential=True, figure=False)
    report = json.loads((tmp_path / "out" / "fleet.json").read_text())
    assert report["failures"] == [] and set(scores["drive"]) == {"car000_drive2_can.csv"}
    assert report["vehicles"]["car000"]["train"] == ["car000_drive0.csv", "car000_drive1.csv.gz"]


def test_a_vehicle_whose_road_turned_wet_is_flagged_and_an_unchanged_one_is_not(tmp_path):
    """The drift flag, on the default preset: two cars of one build, each trained on three ordinary drives; one
    tests on an ordinary drive, the other on one whose road turns wet half-way (the simulator's ``drift``: friction
    1.0 -> 0.45). The online learner follows the wet road's traction (vx's online / offline one-step RMSE 0.22, ay's
    0.71, when this was written) and the car is flagged; the unchanged car's ratios stay at 0.996-1.00."""
    from online_lmn import simulate, write_drive_csv
    from online_lmn.simulator import vehicle_variant
    params = vehicle_variant("v70", seed=3)
    lines = ["vehicle,drive,role"]
    for car, scenario in (("dry", "default"), ("wet", "drift")):
        for d in range(3):
            write_drive_csv(simulate(1200, seed=40 + d, params=params), tmp_path / f"{car}{d}.csv")
            lines.append(f"{car},{car}{d}.csv,train")
        write_drive_csv(simulate(1200, seed=47, params=params, scenario=scenario), tmp_path / f"{car}_test.csv")
        lines.append(f"{car},{car}_test.csv,test")
    (tmp_path / "manifest.csv").write_text("\n".join(lines) + "\n")
    run(tmp_path / "manifest.csv", tmp_path / "out", options={"training": "one-step"}, sequential=True, figure=False)
    summary = json.loads((tmp_path / "out" / "fleet.json").read_text())
    dry, wet = summary["vehicles"]["dry"], summary["vehicles"]["wet"]
    assert summary["drifted"] == ["wet"] and "vx" in wet["drifted_outputs"]
    assert wet["online_offline_rmse_ratio"]["vx"] < 0.5
    assert not dry["drifted"] and min(dry["online_offline_rmse_ratio"].values()) > 0.9
