"""A fleet: one model per vehicle, fitted on its train drives and checked on its test drives, on Dask.

The manifest (CSV) has one row per drive: ``vehicle,drive`` and optionally ``dbc,map,role``.

- ``drive`` is a drive CSV in our schema or a CAN log (any other suffix: every format ``can.LogReader`` reads),
  decoded with ``dbc`` (default our own DBC) and ``map`` (a signal-map TOML or a shipped map's name, default
  ``identity``), exactly as ``online-lmn convert`` does. Relative paths are relative to the manifest's folder.
- ``role`` is ``train`` or ``test``. A vehicle whose rows name no role tests on its last drive and trains on
  the others; where some rows of a vehicle name a role, the rows that leave it empty train.

Per vehicle (one Dask task, :func:`vehicle_task`): its drives are read, a
:class:`~online_lmn.identifier.VehicleIdentifier` is fitted on the train drives (no lag crosses a drive
boundary), and each test drive is scored in ``one-step`` and ``virtual-sensor`` mode, as a virtual sensor over
outages of :data:`FLEET_OUTAGE` seconds (``virtual-sensor-10s``: what a sensor dropout of that length costs, the same
on a short drive as on a long one, where the whole drive's vx drifts further the longer it is), and run prequentially
through the :class:`~online_lmn.online.OnlineIdentifier` (``online``; its lag history restarts at every drive,
what it learned carries on). A vehicle whose online RMSE falls far below the offline one-step RMSE
(ratio < :data:`DRIFT_RATIO` on any output, pooled over its test drives) is flagged as drifted: online learning
gained that much on its test drives, so its model no longer fits how the car behaves and is driven now. With the
default regressors that means the car or road has changed since the training drives (tested: a road that turns wet
is flagged, vx's ratio about 0.2, an unchanged car is not, 0.99-1.00). A model that underfits gains as much from
learning on an unchanged car: with ``regressors="paper"`` 11 of the 16 unchanged cars of ``bench/fleet.py`` are
flagged (ay's and the yaw rate's ratios down to 0.45). Either way the flag says the same: refit on recent drives.

A drive that cannot be read (missing file, corrupt log, wrong schema) is reported with its path and the reason and
never stops the fleet; its vehicle is fitted on the rest. A CAN log interrupted inside (signals stale for a while,
frames lost beyond what the alive counters tolerate, a pause: :func:`online_lmn.canbus.convert.drive_stretches`) is
its uninterrupted stretches of at least 10 s, each a drive of its own (no lag reaches across an interruption): all
train a train drive's vehicle, a test drive's are scored as ``<drive>.1``, ``<drive>.2``, ... (``split_drives`` in
``fleet.json`` and a line on stderr say what was cut). Each task gets paths and small arguments, reads its own
files and returns the model as a JSON dict: nothing large travels through the scheduler, and a worker holds one
vehicle at a time (one thread per worker process). Every vehicle's result depends only on its own drives, so the
scores are the same to the last bit whatever the number of workers and the order of completion.

Outputs in ``OUT/``: ``models/<vehicle>.json``, ``scores.csv`` (``vehicle, drive, output, mode, rmse, nmse,
n``), ``fleet.json`` (per-vehicle summary, drift flags, failures, the fits' warnings, timings, peak memory per
worker) and ``fleet.png``.
"""

from __future__ import annotations

import contextlib
import csv
import os
import re
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .exceptions import ConfigurationError, DataValidationError, LMNWarning
from .persistence import dump_json_atomic, json_safe
from .schema import OUTPUTS

__all__ = ["run", "read_manifest", "DriveEntry", "vehicle_task", "simulated_fleet", "local_cluster", "WORKER_CONFIG",
           "DRIFT_RATIO", "FLEET_OUTAGE", "SCORE_MODES", "SCORE_COLUMNS"]

FORMAT = "online_lmn.fleet"
VERSION = 1
DRIFT_RATIO = 0.75
"""A vehicle whose online / offline one-step RMSE falls below this on an output has drifted (the drift study's
threshold, :data:`online_lmn.studies.ACCEPTANCE` ``drift_after``)."""
FLEET_OUTAGE = 10.0
"""Seconds of each outage of the fleet's ``virtual-sensor-10s`` scores (:mod:`online_lmn.outage`): the fit's hold-out
windows' length (:data:`online_lmn.identifier.HOLDOUT_WINDOW` rows)."""
OUTAGE_MODE = f"virtual-sensor-{FLEET_OUTAGE:g}s"
SCORE_MODES = ("one-step", "virtual-sensor", OUTAGE_MODE, "online")
SCORE_COLUMNS = ["vehicle", "drive", "output", "mode", "rmse", "nmse", "n"]
ROLES = ("train", "test")
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class DriveEntry:
    """One manifest row: paths resolved, role decided."""

    vehicle: str
    drive: str  # as written in the manifest (the name in scores.csv)
    path: str  # resolved
    role: str
    dbc: str | None = None
    map: str | None = None
    line: int = 0  # manifest line, for messages


def read_manifest(path) -> list[DriveEntry]:
    """The manifest's drives, in its order; errors name the file and the line."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DataValidationError(f"{path}: cannot read manifest: {err}") from err
    header = [h.strip() for h in header if h is not None]
    missing = [c for c in ("vehicle", "drive") if c not in header]
    if missing:
        raise DataValidationError(f"{path}: manifest misses column(s) {missing}; it needs vehicle,drive and "
                                  f"optionally dbc,map,role (has {header})")
    unknown = [c for c in header if c not in ("vehicle", "drive", "dbc", "map", "role")]
    if unknown:
        raise DataValidationError(f"{path}: unknown manifest column(s) {unknown}")
    if not rows:
        raise DataValidationError(f"{path}: manifest has no drives")
    base = path.resolve().parent
    parsed = []
    for i, row in enumerate(rows, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        vehicle, drive, role = row.get("vehicle", ""), row.get("drive", ""), row.get("role", "").lower()
        if not vehicle or not drive:
            raise DataValidationError(f"{path}, line {i}: empty vehicle or drive")
        if role and role not in ROLES:
            raise DataValidationError(f"{path}, line {i}: role must be train or test, got {row['role']!r}")

        def local(p):
            return str(p if Path(p).is_absolute() else base / p) if p else None
        dbc = local(row.get("dbc", ""))
        smap = row.get("map", "") or None
        if smap and (smap.endswith(".toml") or "/" in smap):
            smap = local(smap)
        parsed.append(dict(vehicle=vehicle, drive=drive, path=local(drive), role=role, dbc=dbc, map=smap, line=i))
    seen = {}
    for e in parsed:
        key = (e["vehicle"], e["path"])
        if key in seen:
            raise DataValidationError(f"{path}, line {e['line']}: drive {e['drive']!r} of {e['vehicle']!r} "
                                      f"repeats line {seen[key]}")
        seen[key] = e["line"]
    out = []
    for vehicle in dict.fromkeys(e["vehicle"] for e in parsed):
        mine = [e for e in parsed if e["vehicle"] == vehicle]
        named = any(e["role"] for e in mine)
        for k, e in enumerate(mine):
            role = e["role"] or ("train" if named or k < len(mine) - 1 else "test")
            out.append(DriveEntry(**{**e, "role": role}))
    return out


# ---------------------------------------------------------------------------------------------- one vehicle (task)
def _read_drive(entry: DriveEntry) -> tuple[list[pd.DataFrame], dict | None]:
    """A drive's tables: a drive CSV's one; a CAN log's uninterrupted stretches of at least
    :data:`~online_lmn.canbus.convert.MIN_STRETCH` (one, unless the log is interrupted inside:
    :func:`~online_lmn.canbus.convert.drive_stretches`), and for an interrupted log what was cut (else None)."""
    from .schema import read_drive_csv
    if not Path(entry.path).exists():
        raise DataValidationError(f"{entry.path}: no such file")
    from .canbus.convert import (MIN_STRETCH, convert_log_stretches, interrupted, load_map_and_dbc, long_enough,
                                 sniff_table)
    if entry.path.lower().endswith((".csv", ".csv.gz")) and sniff_table(entry.path) is not None:
        return [read_drive_csv(entry.path)], None  # a drive CSV (python-can's CSV logs, header timestamp,..., below)
    smap, db, codec = load_map_and_dbc(entry.map or "identity", entry.dbc)
    tables, interruptions, _ = convert_log_stretches(entry.path, smap, db, codec)
    from .schema import validate_drive
    if not interruptions:
        return [validate_drive(tables[0], source=entry.path)], None
    kept = [validate_drive(df, source=entry.path) for df, ok in zip(tables, long_enough(tables)) if ok]
    if not kept:
        raise DataValidationError(f"{entry.path}: {interrupted(interruptions)}; and no stretch lasts "
                                  f"{MIN_STRETCH:g} s")
    return kept, {"vehicle": None, "drive": entry.drive, "path": entry.path, "stretches": len(kept),
                  "too_short": len(tables) - len(kept), "interruptions": interruptions}


def _peak_rss_mib() -> float:
    try:
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    except (ImportError, OSError):  # pragma: no cover - not on Linux
        return float("nan")


def vehicle_task(vehicle: str, entries: list[dict], options: dict, online_options: dict | None = None) -> dict:
    """Everything for one vehicle (the unit of work a worker runs): read, fit, score, run online.

    ``entries`` are :class:`DriveEntry` fields as dicts (small and picklable); returns plain data: the model as a
    JSON dict, score rows, failures, timings, the worker's peak memory. Failures of single drives are reported
    and the rest go on; a vehicle with no readable train drive is reported failed, without a model. BLAS runs on
    one thread (threadpoolctl), so the result is the same bits in any process."""
    with one_blas_thread():
        result = _vehicle_task(vehicle, entries, options, online_options)
    result["peak_rss_mib"] = _peak_rss_mib()
    return result


def one_blas_thread():
    """A context in which every BLAS a fit uses runs on one thread, wherever the task runs: a worker holds one core,
    and the bits must not depend on it. numpy and scipy bring their own OpenBLAS each, and threadpoolctl limits
    only the libraries already loaded, so scipy's is loaded first: without that, the first vehicle of a fresh
    process (the sequential loop's, in ``bench/fleet.py``) was fitted with scipy's BLAS on every core, and its
    scores differed from the cluster's in the last bits."""
    try:
        import scipy.linalg  # noqa: F401 - loads scipy's BLAS, so that the limit reaches it
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with the fleet extra
        return contextlib.nullcontext()
    return threadpool_limits(limits=1)


def _vehicle_task(vehicle, entries, options, online_options) -> dict:
    from .identifier import VehicleIdentifier
    from .metrics import score_outputs
    from .online import OnlineIdentifier
    from .studies import prequential

    entries = [DriveEntry(**e) for e in entries]
    t0 = time.perf_counter()
    timings, failures, drives, split = {}, [], {}, []
    for e in entries:
        try:
            drives[e.drive], cut = _read_drive(e)
            if cut is not None:
                split.append({**cut, "vehicle": vehicle})
        except (DataValidationError, ConfigurationError, OSError, ValueError) as err:
            failures.append({"vehicle": vehicle, "drive": e.drive, "path": e.path, "stage": "read",
                             "reason": str(err)})
    timings["read_s"] = time.perf_counter() - t0
    train = [e for e in entries if e.role == "train" and e.drive in drives]
    test = [e for e in entries if e.role == "test" and e.drive in drives]
    result = {"vehicle": vehicle, "model": None, "scores": [], "failures": failures, "split": split,
              "train": [e.drive for e in train], "test": [e.drive for e in test], "timings_s": timings,
              "pid": os.getpid()}
    if not train:
        reason = ("none of its train drives could be read (their read failures say why)" if
                  any(e.role == "train" for e in entries) else
                  "the manifest gives it no train drive (a vehicle whose rows name no role trains on all its drives "
                  "but the last, which tests: one drive alone needs role train)")
        failures.append({"vehicle": vehicle, "drive": None, "path": None, "stage": "fit",
                         "reason": f"{reason}: the vehicle is not fitted"})
        return result
    t1 = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:  # (a worker's stderr is no one's: into the report)
            warnings.simplefilter("always", LMNWarning)
            ident = VehicleIdentifier(**options).fit([df for e in train for df in drives[e.drive]])
    except (DataValidationError, ConfigurationError, ValueError, np.linalg.LinAlgError) as err:
        failures.append({"vehicle": vehicle, "drive": None, "path": None, "stage": "fit", "reason": str(err)})
        return result
    result["warnings"] = [{"vehicle": vehicle, "stage": "fit", "warning": w.category.__name__,
                           "message": str(w.message)} for w in caught if issubclass(w.category, LMNWarning)]
    timings["fit_s"] = time.perf_counter() - t1
    result["model"] = ident.to_dict()
    result["leaves"] = {o: net.n_leaves for o, net in ident.networks_.items()}
    t2 = time.perf_counter()
    online = OnlineIdentifier(ident, **(online_options or {}))
    rows = []
    stretches = [(entry, k, df) for entry in test for k, df in enumerate(drives[entry.drive], 1)]
    for e, k, df in stretches:
        name = e.drive if len(drives[e.drive]) == 1 else f"{e.drive}.{k}"  # an interrupted log's stretch k
        try:
            scores = {mode: ident.score(df, mode) for mode in ("one-step", "virtual-sensor")}
            scores[OUTAGE_MODE] = ident.score(df, "virtual-sensor", outage=FLEET_OUTAGE)
            online.new_drive()
            run = prequential(online, df)
            scores["online"] = score_outputs({o: df[o].to_numpy(float) for o in ident.outputs},
                                             {o: run[o].to_numpy(float) for o in ident.outputs})
        except (DataValidationError, ConfigurationError, ValueError) as err:
            failures.append({"vehicle": vehicle, "drive": name, "path": e.path, "stage": "score",
                             "reason": str(err)})
            continue
        for mode in SCORE_MODES:
            for o in ident.outputs:
                s = scores[mode][o]
                rows.append({"vehicle": vehicle, "drive": name, "output": o, "mode": mode, "rmse": s["rmse"],
                             "nmse": s["nmse"], "n": s["n"]})
    timings["score_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    result["scores"] = rows
    return result


def _pooled_rmse(rows: list[dict], mode: str, output: str) -> float:
    sel = [(r["rmse"], r["n"]) for r in rows if r["mode"] == mode and r["output"] == output and r["n"]]
    n = sum(k for _, k in sel)
    return float(np.sqrt(sum(v * v * k for v, k in sel) / n)) if n else float("nan")


def _summary(res: dict) -> dict:
    rows = res["scores"]
    ratio = {}
    for o in OUTPUTS:
        on, off = _pooled_rmse(rows, "online", o), _pooled_rmse(rows, "one-step", o)
        ratio[o] = on / off if np.isfinite(on) and np.isfinite(off) and off > 0 else None
    drifted = [o for o, r in ratio.items() if r is not None and r < DRIFT_RATIO]
    vs = {o: _pooled_rmse(rows, "virtual-sensor", o) for o in OUTPUTS}
    outage = {o: _pooled_rmse(rows, OUTAGE_MODE, o) for o in OUTPUTS}  # (NaN: null in fleet.json, json_safe)
    return {"status": "fitted" if res["model"] is not None else "failed", "train": res["train"],
            "test": res["test"], "leaves": res.get("leaves"),
            "online_offline_rmse_ratio": ratio, "drifted": bool(drifted), "drifted_outputs": drifted,
            "virtual_sensor_rmse": vs, f"virtual_sensor_rmse_outages_{FLEET_OUTAGE:g}s": outage,
            "warnings": [w["message"] for w in res.get("warnings", [])],
            "timings_s": res["timings_s"], "worker_pid": res["pid"], "peak_rss_mib": res["peak_rss_mib"]}


# ---------------------------------------------------------------------------------------------- the fleet
WORKER_CONFIG = {
    # the statistical profiler samples the task's thread every 10 ms, under the GIL: ~11 % of a vehicle's time
    "distributed.worker.profile.enabled": False,
    # Dask sets MALLOC_TRIM_THRESHOLD_ for its workers, which turns off glibc's dynamic mmap threshold: every numpy
    # temporary of 128 KiB and more is then an mmap/munmap pair with fresh zeroed pages (~9 % here); the BLAS
    # thread limits stay
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
}
"""Dask settings for the workers of :func:`local_cluster`. Dask's overhead against a plain loop, 6 vehicles on one
worker: 33 % with Dask's defaults, 9 % with these; ``bench/fleet.py`` (``--dask-defaults`` for the other case) measured
+0.4 % with these on 16 vehicles (2026-12-23). For a cluster of your own, give its workers the
same: ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False`` and no ``MALLOC_TRIM_THRESHOLD_``."""


def local_cluster(n_workers: int | None = None):
    """A ``LocalCluster`` for the fleet: ``n_workers`` processes (default one per core), one thread each, loopback
    only, no dashboard, :data:`WORKER_CONFIG`."""
    import dask
    from dask.distributed import LocalCluster
    n = int(n_workers) if n_workers else (os.cpu_count() or 1)
    if n < 1:
        raise ConfigurationError(f"workers must be at least 1, got {n_workers}")
    with dask.config.set(WORKER_CONFIG):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                            host="127.0.0.1")


def _groups(entries: list[DriveEntry]) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for e in entries:
        groups.setdefault(e.vehicle, []).append(asdict(e))
    return groups


def _model_name(vehicle: str, taken: set) -> str:
    name = _SAFE.sub("_", vehicle).strip("._") or "vehicle"
    stem, k = name, 2
    while name in taken:
        name, k = f"{stem}_{k}", k + 1
    taken.add(name)
    return name


def _workers(client, timeout: float = 60.0) -> int:
    """How many workers the client's cluster has (all of them: ``nthreads`` lists every one); waits for the first
    so that a scheduler without workers is an error, not a run that never ends."""
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (TimeoutError, OSError) as err:
        raise ConfigurationError(f"no Dask worker joined the scheduler {client.scheduler.address} within "
                                 f"{timeout:.0f} s: start some with 'dask worker {client.scheduler.address}'") from err
    return len(client.nthreads())


def _run_sequential(groups, options, online_options, progress):
    out = {}
    for k, (vehicle, entries) in enumerate(groups.items(), start=1):
        out[vehicle] = vehicle_task(vehicle, entries, options, online_options)
        if progress is not None:
            progress.update(k)
    return out


def _run_dask(client, groups, options, online_options, progress):
    from dask.distributed import as_completed
    futures = {client.submit(vehicle_task, vehicle, entries, options, online_options, pure=False,
                             key=f"online-lmn-vehicle-{i}-{_SAFE.sub('_', vehicle)}"): vehicle
               for i, (vehicle, entries) in enumerate(groups.items())}
    out = {}
    for k, fut in enumerate(as_completed(futures), start=1):
        vehicle = futures[fut]
        try:
            out[vehicle] = fut.result()
        except Exception as err:  # a worker died or the task raised past its own handling: report, go on
            out[vehicle] = {"vehicle": vehicle, "model": None, "scores": [], "train": [], "test": [],
                            "timings_s": {}, "pid": None, "peak_rss_mib": float("nan"),
                            "failures": [{"vehicle": vehicle, "drive": None, "path": None, "stage": "task",
                                          "reason": f"{type(err).__name__}: {err}"}]}
        if progress is not None:
            progress.update(k)
    return out


def run(manifest, out, client=None, *, options: dict | None = None, online_options: dict | None = None,
        workers: int | None = None, scheduler: str | None = None, sequential: bool = False,
        progress: bool = False, figure: bool = True) -> pd.DataFrame:
    """Fit and check every vehicle of ``manifest``; write ``out/`` and return the scores (``SCORE_COLUMNS``).

    Parameters
    ----------
    manifest : path
        The manifest CSV (see the module docstring).
    out : path
        Output folder (created, with its parents).
    client : distributed.Client, optional
        Run on this client's cluster. Otherwise ``scheduler`` (an address, ``tcp://HOST:PORT``) is connected to,
        or a ``LocalCluster`` of ``workers`` worker processes (default one per core) is started and closed.
    options : dict, optional
        :class:`~online_lmn.identifier.VehicleIdentifier` keyword arguments (JSON-able).
    online_options : dict, optional
        :class:`~online_lmn.online.OnlineIdentifier` keyword arguments.
    sequential : bool
        No Dask: a plain loop in this process (the baseline of ``bench/fleet.py``; the same results).
    progress : bool
        A progress bar on stderr.
    figure : bool
        Write ``fleet.png`` (needs matplotlib).
    """
    from .cli.progress import Progress
    from .identifier import VehicleIdentifier
    from .online import OnlineIdentifier
    options = dict(options or {})
    online_options = dict(online_options or {})
    VehicleIdentifier(**options).check()  # before any vehicle is fitted: a bad option fails once, not per vehicle
    OnlineIdentifier.check_params(online_options, exclude=("identifier",))
    entries = read_manifest(manifest)
    groups = _groups(entries)
    out = Path(out)
    t0 = time.perf_counter()
    bar = Progress(len(groups), "fleet", enabled=progress)
    cluster_info = {"engine": "sequential"}
    with bar:
        if sequential:
            results = _run_sequential(groups, options, online_options, bar)
        elif client is not None:
            cluster_info = {"engine": "dask", "scheduler": client.scheduler.address, "workers": _workers(client)}
            results = _run_dask(client, groups, options, online_options, bar)
        else:
            from dask.distributed import Client
            if scheduler:
                try:
                    c = Client(scheduler, timeout=30)
                except OSError as err:
                    raise ConfigurationError(f"--scheduler {scheduler}: cannot connect: {err}") from err
                with c:
                    cluster_info = {"engine": "dask", "scheduler": scheduler, "workers": _workers(c)}
                    results = _run_dask(c, groups, options, online_options, bar)
            else:
                with local_cluster(workers) as lc, Client(lc) as c:
                    cluster_info = {"engine": "dask", "scheduler": "LocalCluster", "workers": len(lc.workers)}
                    results = _run_dask(c, groups, options, online_options, bar)
    wall = time.perf_counter() - t0
    return _write(out, manifest, groups, results, options, cluster_info, wall, figure)


def _write(out: Path, manifest, groups, results, options, cluster_info, wall, figure) -> pd.DataFrame:
    import sys

    from .canbus.convert import MIN_STRETCH
    out.mkdir(parents=True, exist_ok=True)
    (out / "models").mkdir(exist_ok=True)
    rows, failures, split, vehicles, taken, cautions = [], [], [], {}, set(), []
    for vehicle in groups:  # manifest order, whatever the order of completion
        res = results[vehicle]
        rows += res["scores"]
        failures += res["failures"]
        cautions += res.get("warnings", [])
        split += res.get("split", [])
        summary = _summary(res)
        if res["model"] is not None:
            name = _model_name(vehicle, taken)
            dump_json_atomic(res["model"], out / "models" / f"{name}.json")
            summary["model"] = f"models/{name}.json"
        vehicles[vehicle] = summary
    for f in failures:
        print(f"fleet: {f['vehicle']}: {f['stage']} failed: {f['reason']}", file=sys.stderr)  # reasons name files
    for w in cautions:
        print(f"fleet: {w['vehicle']}: {w['stage']}: warning: {w['message']}", file=sys.stderr)
    for c in split:
        short = f"; {c['too_short']} shorter than {MIN_STRETCH:g} s left out" if c["too_short"] else ""
        print(f"fleet: {c['vehicle']}: {c['path']} is interrupted {len(c['interruptions'])} time(s) inside: its "
              f"{c['stretches']} stretch(es) are drives of their own (a test drive's scored as {c['drive']}.1, ...)"
              f"{short}", file=sys.stderr)
    scores = pd.DataFrame(rows, columns=SCORE_COLUMNS)
    tmp = out / ".scores.csv.tmp"
    scores.to_csv(tmp, index=False)
    os.replace(tmp, out / "scores.csv")
    peak = {}
    for s in vehicles.values():
        if s["worker_pid"] is not None and np.isfinite(s["peak_rss_mib"]):
            peak[str(s["worker_pid"])] = max(peak.get(str(s["worker_pid"]), 0.0), s["peak_rss_mib"])
    report = {"format": FORMAT, "version": VERSION, "manifest": str(manifest), "options": options,
              "cluster": cluster_info, "drift_ratio_threshold": DRIFT_RATIO,
              "vehicles": vehicles, "drifted": [v for v, s in vehicles.items() if s["drifted"]],
              "failures": failures, "warnings": cautions, "split_drives": split, "n_vehicles": len(vehicles),
              "n_fitted": sum(s["status"] == "fitted" for s in vehicles.values()),
              "timings_s": {"wall": wall, "tasks": sum(s["timings_s"].get("total_s", 0.0) for s in vehicles.values())},
              "peak_rss_mib_per_worker": peak, "figure": None}
    if figure:
        try:
            _figure(scores, vehicles, out / "fleet.png")
            report["figure"] = "fleet.png"
        except ImportError:
            print("fleet: matplotlib is not installed: no fleet.png (pip install 'online-lmn[fleet]')",
                  file=sys.stderr)
    dump_json_atomic(json_safe(report), out / "fleet.json")
    return scores


def _figure(scores: pd.DataFrame, vehicles: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(vehicles)
    x = np.arange(len(names))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(max(6.0, 0.25 * len(names) + 3), 6.5), sharex=True)
    width = 0.8 / len(OUTPUTS)
    for k, o in enumerate(OUTPUTS):
        sel = scores[(scores["mode"] == "virtual-sensor") & (scores["output"] == o)]
        nmse = []
        for v in names:  # pooled over the vehicle's test drives: NMSE weighted by their rows
            g = sel[(sel["vehicle"] == v) & (sel["n"] > 0)]
            nmse.append(float(np.average(g["nmse"], weights=g["n"])) if len(g) else np.nan)
        ax1.bar(x + (k - 1) * width, nmse, width, label=o)
        ratio = [vehicles[v]["online_offline_rmse_ratio"].get(o) for v in names]
        ax2.plot(x, [r if r is not None else np.nan for r in ratio], "o", label=o)
    ax1.set_yscale("log")
    ax1.set_ylabel("virtual-sensor NMSE\n(test drives)")
    ax1.legend(fontsize=8, ncol=3)
    ax2.axhline(DRIFT_RATIO, color="r", lw=1, ls="--", label=f"drift threshold {DRIFT_RATIO}")
    ax2.axhline(1.0, color="k", lw=0.5)
    for i, v in enumerate(names):
        if vehicles[v]["status"] != "fitted":
            ax2.axvspan(i - 0.5, i + 0.5, color="0.85")
    ax2.set_ylabel("online / offline\none-step RMSE")
    ax2.set_xticks(x)
    ax2.set_xticklabels(names, rotation=90, fontsize=7)
    ax2.legend(fontsize=8, ncol=4)
    fig.suptitle(f"fleet: {len(names)} vehicles, {sum(vehicles[v]['drifted'] for v in names)} drifted, "
                 f"{sum(vehicles[v]['status'] != 'fitted' for v in names)} failed")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------- simulated fleets
def simulated_fleet(folder, n_vehicles: int = 4, n_drives: int = 3, n_rows: int = 2500, seed: int = 0,
                    spread: float = 0.1, base: str = "v70", scenario: str = "default") -> Path:
    """Drive CSVs of ``n_vehicles`` variants of ``base`` (:func:`online_lmn.simulator.vehicle_variant`),
    ``n_drives`` each, and their manifest ``folder/manifest.csv`` (the last drive of each vehicle tests)."""
    from .schema import write_drive_csv
    from .simulator import simulate, vehicle_variant
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["vehicle,drive"]
    for v in range(n_vehicles):
        params = vehicle_variant(base, seed=seed * 100_003 + v, spread=spread)
        for d in range(n_drives):
            df = simulate(n_rows, seed=(seed * 100_003 + v) * 1_000 + d, scenario=scenario, params=params)
            name = f"car{v:03d}_drive{d}.csv"
            write_drive_csv(df, folder / name)
            lines.append(f"car{v:03d},{name}")
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")
    return folder / "manifest.csv"
