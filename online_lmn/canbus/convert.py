"""A recorded drive (any CAN log python-can reads) to a 10 Hz table in our schema, through the same adapter that
serves in the car, so a model fitted on the table sees exactly what the service will."""

from __future__ import annotations

import logging
import math

import numpy as np
import pandas as pd

from ..exceptions import DataValidationError
from ..schema import INPUTS, OPTIONAL, OUTPUTS, SAMPLE_PERIOD
from .adapter import TickAdapter

__all__ = ["LogReadError", "csv_header", "ticks_to_frame", "drive_stretches", "interrupted", "convert_messages",
           "convert_log", "convert_log_stretches", "load_map_and_dbc", "log_frames", "sniff_table", "MIN_STRETCH",
           "long_enough"]

logger = logging.getLogger(__name__)

MIN_STRETCH = 10.0
"""Seconds: the shortest stretch of an interrupted drive kept as a drive of its own (``convert --split``'s default
``--min-duration``, and the fleet's)."""

TEXT_LOGS = (".log", ".asc", ".csv", ".trc")
"""python-can's line-based log formats (uncompressed): the ones whose last line a recording cut off mid-write
leaves incomplete, which :func:`log_frames` skips."""


def csv_header(path) -> list[str] | None:
    """The first line of a ``.csv`` or ``.csv.gz`` file split at its commas (a byte-order mark dropped); None for a
    file of another suffix."""
    import gzip
    from pathlib import Path
    p = Path(path)
    name = p.name.lower()
    if not name.endswith((".csv", ".csv.gz")):
        return None
    opener = gzip.open if name.endswith(".gz") else open
    with opener(p, "rt", encoding="utf-8-sig", errors="replace") as fh:
        return fh.readline().strip().split(",")


def sniff_table(path) -> str | None:
    """For a ``.csv`` (or ``.csv.gz``) file that is not a python-can CSV log, what it looks like instead (a
    message naming the file, for an error); None for python-can's CSV logs and for files of other formats."""
    from pathlib import Path

    from ..schema import REQUIRED
    p = Path(path)
    try:
        fields = csv_header(p)
    except OSError as err:
        return f"{p}: cannot read: {err}"
    if fields is None:
        return None
    cols = [c.strip() for c in fields]
    if cols[:2] == ["timestamp", "arbitration_id"]:
        return None  # python-can's CSV log format
    if len(fields) == 1 and ";" in fields[0]:
        return (f"{p}: a ';'-separated table; drive CSVs (our schema) and python-can CSV logs are "
                f"comma-separated")
    if set(cols) & set(REQUIRED + OPTIONAL):
        missing = [c for c in REQUIRED if c not in cols]
        if missing:
            return f"{p}: looks like a drive CSV but misses column(s) {missing} (has {cols[:10]})"
        return f"{p}: is a drive CSV (our schema, 10 Hz), not a CAN log"
    return (f"{p}: neither a drive CSV (columns {list(REQUIRED)}) nor a python-can CSV log (header "
            f"timestamp,arbitration_id,...); its header is {cols[:8]}")


def load_map_and_dbc(map_name: str = "identity", dbc=None, frame_ids: dict | None = None):
    """(signal map, the DBC it reads, our codec): a map file or shipped map name, a DBC path (default our own
    vehicle_dynamics.dbc) and overrides ``message -> frame id`` (ours are the ``LMN_*`` messages)."""
    from ..exceptions import ConfigurationError
    from .database import LMNCodec, load_dbc
    from .signal_map import load_signal_map
    smap = load_signal_map(map_name)
    ids = {**smap.frame_ids, **(frame_ids or {})}
    ours = {n: ids.pop(n) for n in list(ids) if n.startswith("LMN_")}
    codec = LMNCodec(frame_ids=ours)
    db = load_dbc(dbc, strict=smap.strict) if dbc else codec.db
    foreign = sorted(set(ids) - smap.messages)
    if foreign:  # a frame id for a message nobody reads would silently do nothing
        raise ConfigurationError(f"frame id given for {foreign}: neither one of our messages "
                                 f"{sorted(codec.messages)} nor one the map {smap.name!r} reads "
                                 f"{sorted(smap.messages)}")
    smap.frame_ids = ids
    return smap, db, codec


class LogReadError(DataValidationError):
    """A CAN log that its python-can reader could not read to the end (the message names the file and where)."""


def log_frames(path):
    """Every frame of the CAN log ``path``, in turn (``can.LogReader``: any format python-can reads). A reader's
    failure (python-can's parsers raise what they raise: ``ValueError``, ``struct.error``...) is a
    :class:`LogReadError` that names the file and where the reader stopped: after how many frames, and the last
    one's timestamp (a malformed line inside a text log, a file cut off inside a binary one's record). A text log
    whose last line alone is incomplete (:func:`_cut_off_at`: a recording cut off mid-write) gives every frame
    before it, with a warning. A log with no frame at all (an empty file, or text that none of the reader's lines
    parse as a frame) is a :class:`LogReadError` too: there is nothing to replay or convert."""
    import can
    from pathlib import Path
    if Path(path).is_dir():
        raise LogReadError(f"{path}: a folder, not a CAN log")
    n, last = 0, None
    try:
        with can.LogReader(str(path)) as reader:
            for msg in reader:
                n, last = n + 1, msg.timestamp
                yield msg
    except Exception as err:  # noqa: BLE001 - the reader's own exceptions (the consumer's never arrive here)
        if n and _cut_off_at(path, n):
            logger.warning("%s: its last line is incomplete (a recording cut off mid-write?): skipped, after frame %d "
                           "(timestamp %s)", path, n, last)
            return
        where = f"after frame {n} (timestamp {last})" if n else "before its first frame"
        raise LogReadError(f"{path}: cannot read CAN log {where}: {type(err).__name__}: {err}") from err
    if not n:
        raise LogReadError(f"{path}: python-can's reader found no CAN frame in it (is it a CAN log of that format?)")


def _cut_off_at(path, n: int) -> bool:
    """Whether the text log ``path``, whose reader failed after ``n`` frames, failed on an incomplete last line
    alone (no newline at the end of the file), the mark of a recording cut off mid-write: read without that line, it
    gives those ``n`` frames and no error."""
    import can
    import tempfile
    from pathlib import Path
    p = Path(path)
    if p.suffix.lower() not in TEXT_LOGS:
        return False
    data = p.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    with tempfile.TemporaryDirectory() as tmp:
        whole = Path(tmp) / f"complete{p.suffix}"
        whole.write_bytes(data[:data.rfind(b"\n") + 1])
        try:
            with can.LogReader(str(whole)) as reader:
                return sum(1 for _ in reader) == n
        except Exception:  # noqa: BLE001 - the failure lies before the last line: the caller's error stands
            return False


def convert_log(path, signal_map, db, codec=None) -> tuple[pd.DataFrame, dict]:
    """A CAN log file (any format ``can.LogReader`` reads) to a drive table and the adapter's statistics; every
    failure of the file is a :class:`DataValidationError` that names it, an interrupted drive too
    (:func:`drive_stretches`; :func:`convert_log_stretches` gives its stretches)."""
    tables, interruptions, stats = convert_log_stretches(path, signal_map, db, codec)
    if interruptions:
        raise DataValidationError(f"{path}: {interrupted(interruptions)}")
    return tables[0], stats


def convert_log_stretches(path, signal_map, db, codec=None) -> tuple[list[pd.DataFrame], list[dict], dict]:
    """A CAN log file to its uninterrupted stretches (:func:`drive_stretches`: the tables, what interrupts them) and
    the adapter's statistics; a failure of the file is a :class:`DataValidationError` that names it."""
    what = sniff_table(path)
    if what is not None:
        raise DataValidationError(f"{what}; convert reads CAN logs")
    ticks, adapter = _ticks(log_frames(path), signal_map, db, codec)
    channels = ", ".join(f"{c} ({n} frames)" for c, n in sorted(adapter.other_channels.items()))
    if channels and signal_map.channel is None:  # a log of several buses: which one is the car's we map?
        raise DataValidationError(f"{path}: the map's messages are on more than one channel: {adapter.channel} "
                                  f"({adapter.stats['decoded']} frames decoded) and {channels}, a log of several "
                                  "buses; say which to read: convert --log-channel, or [bus] channel in the map")
    try:
        tables, interruptions = drive_stretches(ticks, signal_map)
    except DataValidationError as err:  # the table's (no tick with every signal, ...)
        where = f" (the map's messages came on channel(s) {channels}, not on {signal_map.channel})" if (
            channels and not adapter.stats["decoded"]) else ""
        raise DataValidationError(f"{path}: {err}{where}") from err
    return tables, interruptions, dict(adapter.stats)


def _ticks(messages, signal_map, db, codec) -> tuple[list, TickAdapter]:
    """Every tick of ``messages`` through the service's adapter, and the adapter (its statistics, its channels)."""
    ticks = []
    adapter = TickAdapter(signal_map, db, ticks.append, codec=codec)
    adapter.feed(messages)
    return ticks, adapter


def convert_messages(messages, signal_map, db, codec=None) -> tuple[pd.DataFrame, dict]:
    """Decode ``messages`` into one row per tick; returns the table and the adapter's statistics."""
    ticks, adapter = _ticks(messages, signal_map, db, codec)
    return ticks_to_frame(ticks, signal_map), dict(adapter.stats)


def long_enough(tables: list, seconds: float = MIN_STRETCH) -> list[bool]:
    """Per stretch (:func:`drive_stretches`), whether it lasts ``seconds`` or more."""
    return [len(df) * SAMPLE_PERIOD >= seconds - 1e-9 for df in tables]


def ticks_to_frame(ticks, signal_map) -> pd.DataFrame:
    """Rows of our signals, ``t`` rebased to start at 0 on the uniform 10 Hz grid (:func:`drive_stretches`); a drive
    interrupted inside (stale signals, a gap) is an error that says where and why."""
    tables, interruptions = drive_stretches(ticks, signal_map)
    if interruptions:
        raise DataValidationError(interrupted(interruptions))
    return tables[0]


def drive_stretches(ticks, signal_map) -> tuple[list[pd.DataFrame], list[dict]]:
    """The uninterrupted stretches of ``ticks`` as drive tables, and what interrupts them.

    Leading and trailing ticks that miss a signal (before every signal has been seen, after one stops) are dropped.
    Inside, the drive is interrupted by ticks that miss a signal (stale) and by a gap that no tick stands for
    (:attr:`online_lmn.canbus.adapter.Tick.gap`: the alive counters jumped, or the frames paused). A drive table is
    one uninterrupted 10 Hz stretch (a lag reaching across would read another moment of the drive), so each stretch
    is a table of its own. ``t`` is on the 10 Hz grid from the first complete tick: the first
    stretch starts at 0, a later one at its first tick's frame time from there (to the 0.1 s). Per interruption: its
    ``start`` and ``end`` (s, the last complete tick before it and the first after it), the ticks it spans
    (``ticks``, those missing a signal; 0 for a gap alone), the ``stale`` signals, those whose frames came but
    carried no measurement (``unavailable``: marked invalid, or sent as not available) and whether a ``gap`` is in
    it. An optional signal (the rear slips) that no tick has a value of (sent as not available throughout: a
    front-wheel-drive car's drive replayed from a table without them) is not a column of the tables."""
    cols = [c for c in INPUTS + OUTPUTS + OPTIONAL if c in signal_map.provides]  # the rear slips where the map has them
    missing_cols = [c for c in INPUTS + OUTPUTS if c not in signal_map.provides]
    if missing_cols:
        raise DataValidationError(f"the signal map provides no {missing_cols}: cannot make a drive table")
    ticks = list(ticks)
    data = np.array([[t.sample.get(c, math.nan) for c in cols] for t in ticks], dtype=float).reshape(-1, len(cols))
    never = [k for k, c in enumerate(cols) if c in OPTIONAL and not np.isfinite(data[:, k]).any()]
    if never and len(ticks):
        logger.info("%s: no value in the log (not available): not a column of the drive table",
                    ", ".join(cols[k] for k in never))
        keep = [k for k in range(len(cols)) if k not in never]
        cols, data = [cols[k] for k in keep], data[:, keep]
    good = np.isfinite(data).all(axis=1)
    if not good.any():
        raise DataValidationError("no tick has every signal: is it the right DBC and map for this log?")
    first, last = int(np.argmax(good)), len(good) - int(np.argmax(good[::-1]))
    t0 = ticks[first].t
    tables, interruptions, start, i = [], [], first, first + 1
    while True:
        if i < last and good[i] and not ticks[i].gap:
            i += 1
            continue
        tables.append(_table(data[start:i], cols, ticks[start].t - t0 if tables else 0.0))  # ticks start .. i - 1
        if i == last:
            break
        j = i  # ticks i .. j - 1 miss a signal (none for a gap alone); j resumes (good: tick last - 1 is)
        while not good[j]:
            j += 1
        missing = [c for k, c in enumerate(cols) if not np.isfinite(data[i:j, k]).all()]
        stale = set().union(*(ticks[k].stale for k in range(i, j)))
        interruptions.append({"start": round(ticks[i - 1].t - t0, 3), "end": round(ticks[j].t - t0, 3),
                              "ticks": j - i, "first_tick": i, "stale": [c for c in missing if c in stale],
                              "unavailable": [c for c in missing if c not in stale],
                              "gap": any(ticks[k].gap for k in range(i, j + 1))})
        start, i = j, j + 1
    return tables, interruptions


def _table(rows: np.ndarray, cols: list, start: float) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=cols)
    df.insert(0, "t", np.round(round(start, 1) + np.arange(len(df)) * SAMPLE_PERIOD, 6))
    return df


def interrupted(interruptions: list[dict], shown: int = 5) -> str:
    """What interrupts a drive (:func:`drive_stretches`), for an error: where (s from its first complete tick) and
    why, and what to do."""
    parts = []
    for it in interruptions[:shown]:
        why = []
        if it["stale"]:
            why.append(f"{', '.join(it['stale'])} stale for {it['ticks']} tick(s) from tick {it['first_tick']}")
        if it["unavailable"]:
            why.append(f"{', '.join(it['unavailable'])} without a measurement (marked invalid or not available) in "
                       f"{it['ticks']} tick(s) from tick {it['first_tick']}")
        if it["gap"] and it["end"] < it["start"]:
            why.append(f"frame time goes back {it['start'] - it['end']:.3g} s: two logs joined, or a clock reset")
        elif it["gap"]:
            why.append(f"no tick for {it['end'] - it['start']:.3g} s: frames lost or paused")
        parts.append(f"{it['start']:.1f}-{it['end']:.1f} s ({'; '.join(why)})")
    more = f" and {len(interruptions) - shown} more" if len(interruptions) > shown else ""
    n = len(interruptions)
    return (f"the drive is interrupted {n} time{'s' if n > 1 else ''} inside, at {', '.join(parts)}{more}: a drive "
            "table is one uninterrupted 10 Hz stretch (a lag would reach across); convert --split writes each "
            "stretch as a drive of its own, which fit takes together")
