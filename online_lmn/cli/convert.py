"""``online-lmn convert LOG --dbc DBC --map MAP -o DATA.csv [--split]``: a recorded drive to a 10 Hz table in our
schema (with ``--split``, one table per uninterrupted stretch)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from ..canbus.convert import MIN_STRETCH
from .canopts import add_log_channel_argument, add_map_arguments, load_map_and_dbc


def _seconds(text: str) -> float:
    import argparse
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return v


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("convert", help="decode a CAN log to a 10 Hz drive CSV",
                              description="Decode a CAN log (any format python-can reads: asc, blf, log, csv, "
                                          "trc, .gz) with a DBC and a signal map into a drive CSV, through the "
                                          "same adapter as 'serve'. A drive interrupted inside (signals stale, "
                                          "or a gap: frames lost beyond what the alive counters tolerate, a pause "
                                          "in the frames) is an error that says where; --split writes each "
                                          "uninterrupted stretch as a drive of its own.")
    p.add_argument("log", help="CAN log file")
    add_map_arguments(p)
    p.add_argument("-o", "--output", required=True,
                   help="drive CSV to write (with --split: OUTPUT's name numbered, drive.csv -> drive.1.csv, "
                        "drive.2.csv, ...)")
    add_log_channel_argument(p, "read", "; default: the map's [bus] channel")
    p.add_argument("--split", action="store_true",
                   help="write each uninterrupted stretch of the drive as a drive CSV of its own ('fit' takes "
                        "them together; no lag reaches across an interruption)")
    p.add_argument("--min-duration", type=_seconds, default=None, metavar="SECONDS",
                   help="with --split: a stretch shorter than this is not written (reported as skipped; "
                        f"default {MIN_STRETCH:g} s)")
    p.set_defaults(func=run)


def numbered(output, n: int) -> Path:
    """The ``n``-th stretch's file of ``output``: ``drive.csv`` -> ``drive.<n>.csv`` (``drive`` -> ``drive.<n>``)."""
    p = Path(output)
    return p.with_name(f"{p.stem}.{n}{p.suffix}") if p.suffix.lower() == ".csv" else p.with_name(f"{p.name}.{n}")


def _check_kinematics(tables, smap) -> None:
    """A warning where a converted drive's kinematics say a sign or a unit of the map is off
    (:func:`online_lmn.schema.kinematic_mixup`): the table is written as decoded, and ``fit`` would refuse it."""
    from ..schema import kinematic_mixup
    for df in tables:
        mixup = kinematic_mixup(df)
        if mixup is not None:
            print(f"warning: the drive decoded with the map {smap.name!r}: {mixup}. Check the map's scale, unit and "
                  "sign of those signals; fit refuses the drive as it is", file=sys.stderr)
            return


def _driven_axle(tables) -> str | None:
    """Which axle the converted drives' slips say drives the car (:func:`online_lmn.schema.driven_axle`), said on
    stderr where it is not the presets' default (the front), with the ``--drive`` to fit with."""
    from ..schema import DRIVES_OF_AXLE, driven_axle
    axle = driven_axle(tables)
    if axle in ("rear", "both"):
        wheels = "rear wheels" if axle == "rear" else "wheels of both axles"
        print(f"the slips say the car drives its {wheels}: fit it with --drive {DRIVES_OF_AXLE[axle]} (the default, "
              f"fwd, reads the front slips as the driven ones)", file=sys.stderr)
    return axle


def run(args) -> int:
    from ..canbus.adapter import frame_report
    from ..canbus.convert import convert_log, convert_log_stretches, long_enough
    from ..schema import SAMPLE_PERIOD, write_drive_csv
    from .paths import check_outputs
    inputs = {"LOG": args.log, "--dbc": args.dbc, "--map": args.map}
    check_outputs(inputs, {"-o": args.output})
    if args.min_duration is not None and not args.split:
        from ..exceptions import ConfigurationError
        raise ConfigurationError("--min-duration is for --split")
    shortest = MIN_STRETCH if args.min_duration is None else args.min_duration
    smap, db, codec = load_map_and_dbc(args)
    if args.log_channel is not None:
        from ..canbus.signal_map import check_channel
        smap.channel = check_channel("--log-channel", args.log_channel)
    if not args.split:
        df, stats = convert_log(args.log, smap, db, codec)
        _check_kinematics([df], smap)
        write_drive_csv(df, args.output)
        axle = _driven_axle([df])
        print(json.dumps({"rows": len(df), "output": args.output, "driven_axle": axle,
                          **frame_report(stats)}))  # serve's layout
        return 0
    tables, interruptions, stats = convert_log_stretches(args.log, smap, db, codec)
    ok = long_enough(tables, shortest)
    kept = [df for df, keep in zip(tables, ok) if keep]
    skipped = [{"start": float(df["t"].iloc[0]), "rows": len(df)} for df, keep in zip(tables, ok) if not keep]
    paths = [numbered(args.output, n) for n in range(1, len(kept) + 1)]
    check_outputs(inputs, {f"-o (stretch {n})": p for n, p in enumerate(paths, 1)})
    _check_kinematics(kept, smap)
    for df, p in zip(kept, paths):
        write_drive_csv(df, p)
    left = numbered(args.output, len(kept) + 1)
    if left.exists():  # an earlier conversion's: 'fit drive.*.csv' would take it along
        print(f"warning: {left} is not one of this conversion's stretches (an earlier run's?): remove it before "
              "taking the stretches together by a wildcard", file=sys.stderr)
    for s in skipped:
        print(f"warning: the stretch from {s['start']:g} s ({s['rows']} rows) is shorter than --min-duration "
              f"{shortest:g} s: not written", file=sys.stderr)
    if not kept:
        from ..exceptions import DataValidationError
        raise DataValidationError(f"{args.log}: no stretch of the drive lasts --min-duration {shortest:g} s "
                                  f"(the longest: {max(len(df) for df in tables) * SAMPLE_PERIOD:g} s)")
    axle = _driven_axle(kept)
    print(json.dumps({"rows": sum(len(df) for df in kept), "output": [str(p) for p in paths], "driven_axle": axle,
                      "drives": [{"output": str(p), "rows": len(df), "start": float(df["t"].iloc[0])}
                                 for df, p in zip(kept, paths)],
                      "interruptions": interruptions, "skipped": skipped, **frame_report(stats)}))
    return 0
