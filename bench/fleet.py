"""The fleet on Dask: speed-up with workers, Dask's overhead against a plain loop, memory per worker, and what a
big fleet would take.

Run: ``python bench/fleet.py`` (needs the ``fleet`` extra; about half an hour on 2 cores with the defaults, the
drives simulated once beforehand; ``--vehicles 16``: 10 minutes).

- A simulated fleet: ``--vehicles`` (64) variants of the V70 (mass, inertia, weight distribution and tyres within
  +-10 %, :func:`online_lmn.simulator.vehicle_variant`), ``--drives`` (4) drives of ``--rows`` (2,500) rows each;
  three train, the last tests. Written once to ``--data`` and reused.
- The same work three ways, in one run: a plain sequential loop in this process without Dask (the baseline), a
  ``LocalCluster`` with 1 worker process, and with 2. Each worker has one thread; the loop runs its BLAS on one
  thread too (as every task does), so all three compute the same bits (checked).
- Reported: wall time of each (the cluster's start-up apart), the 2-worker speed-up over 1 worker, Dask's overhead
  per drive at 1 worker against the loop, and the peak RSS of each worker process.
- ``--scale-drives`` (100): one vehicle with that many drives, timed alone, for the extrapolation to a big fleet.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from online_lmn import fleet


def manifest_for(folder: Path, vehicles: int, drives: int, rows: int) -> Path:
    tag = folder / f"fleet_{vehicles}x{drives}x{rows}"
    m = tag / "manifest.csv"
    if not m.exists():
        t0 = time.perf_counter()
        fleet.simulated_fleet(tag, n_vehicles=vehicles, n_drives=drives, n_rows=rows, seed=0)
        print(f"simulated {vehicles} x {drives} drives of {rows} rows in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
    return m


def timed_cluster(manifest, out, workers, options):
    from dask.distributed import Client
    t0 = time.perf_counter()
    with fleet.local_cluster(workers) as lc, Client(lc) as c:  # the cluster `online-lmn fleet` starts
        c.wait_for_workers(workers)
        start = time.perf_counter() - t0
        t1 = time.perf_counter()
        scores = fleet.run(manifest, out, c, options=options, figure=False)
        wall = time.perf_counter() - t1
    report = json.loads((Path(out) / "fleet.json").read_text())
    return scores, wall, start, report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=64)
    ap.add_argument("--drives", type=int, default=4)
    ap.add_argument("--rows", type=int, default=2500)
    ap.add_argument("--scale-drives", type=int, default=100, help="drives of the one big vehicle (0: skip)")
    ap.add_argument("--dask-defaults", action="store_true",
                    help="workers with Dask's default settings instead of fleet.WORKER_CONFIG (to see the difference)")
    ap.add_argument("--training", default="simulation", choices=["one-step", "simulation"])
    ap.add_argument("--regressors", default="paper")
    ap.add_argument("--data", default="/tmp/online_lmn_bench_fleet", help="where the simulated drives go")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    args = ap.parse_args()
    data = Path(args.data)
    options = {"regressors": args.regressors, "training": args.training}
    manifest = manifest_for(data, args.vehicles, args.drives, args.rows)
    if args.dask_defaults:
        fleet.WORKER_CONFIG.clear()
    n_drives = args.vehicles * args.drives

    t0 = time.perf_counter()
    seq = fleet.run(manifest, data / "out_seq", options=options, sequential=True, figure=False)
    t_seq = time.perf_counter() - t0
    print(f"sequential loop, no Dask: {t_seq:8.1f} s", file=sys.stderr)
    one, t_one, s_one, r_one = timed_cluster(manifest, data / "out_1", 1, options)
    print(f"LocalCluster, 1 worker:   {t_one:8.1f} s (+ {s_one:.1f} s start-up)", file=sys.stderr)
    two, t_two, s_two, r_two = timed_cluster(manifest, data / "out_2", 2, options)
    print(f"LocalCluster, 2 workers:  {t_two:8.1f} s (+ {s_two:.1f} s start-up)", file=sys.stderr)
    same = seq.equals(one) and seq.equals(two)

    res = {
        "vehicles": args.vehicles, "drives_per_vehicle": args.drives, "rows_per_drive": args.rows,
        "options": options, "cores": os.cpu_count(),
        "wall_s": {"sequential": t_seq, "workers_1": t_one, "workers_2": t_two},
        "startup_s": {"workers_1": s_one, "workers_2": s_two},
        "speedup_2_over_1": t_one / t_two,
        "speedup_2_over_1_with_startup": (t_one + s_one) / (t_two + s_two),
        "per_drive_s": {"sequential": t_seq / n_drives, "workers_1": t_one / n_drives,
                        "workers_2": t_two / n_drives},
        "dask_overhead_1_worker": t_one / t_seq - 1.0,
        "peak_rss_mib_per_worker": {"workers_1": r_one["peak_rss_mib_per_worker"],
                                    "workers_2": r_two["peak_rss_mib_per_worker"]},
        "scores_identical": bool(same), "failures": len(r_two["failures"]),
        "drifted": r_two["drifted"],
    }
    if args.scale_drives:
        big = manifest_for(data, 1, args.scale_drives, args.rows)
        t1 = time.perf_counter()
        fleet.run(big, data / "out_big", options=options, sequential=True, figure=False)
        t_big = time.perf_counter() - t1
        rep = json.loads((data / "out_big" / "fleet.json").read_text())
        res["one_vehicle"] = {"drives": args.scale_drives, "wall_s": t_big,
                              "peak_rss_mib": max(rep["peak_rss_mib_per_worker"].values()),
                              "timings_s": rep["vehicles"]["car000"]["timings_s"]}
        # 10,000 vehicles x 100 drives on 100 cores: one vehicle per core at a time, 100 rounds of the measured
        # vehicle (plus the overhead measured at 1 worker); memory is one such vehicle per worker
        res["extrapolated_10000_vehicles_100_drives_100_cores_h"] = \
            10_000 / 100 * t_big * (1.0 + max(res["dask_overhead_1_worker"], 0.0)) / 3600.0

    print(f"\nfleet of {args.vehicles} vehicles x {args.drives} drives x {args.rows} rows, training={args.training}")
    print(f"  wall:      sequential {t_seq:.1f} s, 1 worker {t_one:.1f} s, 2 workers {t_two:.1f} s "
          f"(start-up {s_one:.1f} / {s_two:.1f} s apart)")
    print(f"  speed-up:  2 workers over 1: {res['speedup_2_over_1']:.2f}x "
          f"({res['speedup_2_over_1_with_startup']:.2f}x with start-up)   target >= 1.7x")
    print(f"  per drive: sequential {res['per_drive_s']['sequential']:.3f} s, 1 worker "
          f"{res['per_drive_s']['workers_1']:.3f} s: Dask overhead {100 * res['dask_overhead_1_worker']:+.1f} %"
          f"   target <= 10 %")
    print(f"  memory:    peak RSS per worker (MiB) {res['peak_rss_mib_per_worker']}")
    print(f"  same scores in all three runs: {same}")
    if "one_vehicle" in res:
        ov = res["one_vehicle"]
        print(f"  one vehicle with {ov['drives']} drives: {ov['wall_s']:.1f} s, peak RSS {ov['peak_rss_mib']:.0f} MiB; "
              f"10,000 vehicles x 100 drives on 100 cores: about "
              f"{res['extrapolated_10000_vehicles_100_drives_100_cores_h']:.1f} h")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
