"""``online-lmn convert LOG --dbc DBC --map MAP -o DATA.csv``: a recorded drive to a 10 Hz table in our schema."""

from __future__ import annotations

import json

from .canopts import add_map_arguments, load_map_and_dbc


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("convert", help="decode a CAN log to a 10 Hz drive CSV",
                              description="Decode a CAN log (any format python-can reads: asc, blf, log, csv, "
                                          "trc, .gz) with a DBC and a signal map into a drive CSV, through the "
                                          "same adapter as 'serve'.")
    p.add_argument("log", help="CAN log file")
    add_map_arguments(p)
    p.add_argument("-o", "--output", required=True, help="drive CSV to write")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..canbus.convert import convert_log
    from ..schema import write_drive_csv
    from .paths import check_outputs
    check_outputs({"LOG": args.log, "--dbc": args.dbc, "--map": args.map}, {"-o": args.output})
    smap, db, codec = load_map_and_dbc(args)
    df, stats = convert_log(args.log, smap, db, codec)
    write_drive_csv(df, args.output)
    from ..canbus.adapter import frame_report
    print(json.dumps({"rows": len(df), "output": args.output, **frame_report(stats)}))  # serve's layout
    return 0
