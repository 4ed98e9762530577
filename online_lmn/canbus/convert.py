"""A recorded drive (any CAN log python-can reads) to a 10 Hz table in our schema, through the same adapter that
serves in the car, so a model fitted on the table sees exactly what the service will."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ..exceptions import DataValidationError
from ..schema import INPUTS, OUTPUTS, SAMPLE_PERIOD
from .adapter import TickAdapter

__all__ = ["ticks_to_frame", "convert_messages", "convert_log", "load_map_and_dbc"]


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


def convert_log(path, signal_map, db, codec=None) -> tuple[pd.DataFrame, dict]:
    """A CAN log file (any format ``can.LogReader`` reads) to a drive table and the adapter's statistics; every
    failure is a :class:`DataValidationError` that names the file."""
    import can

    from ..exceptions import LMNError
    try:
        with can.LogReader(str(path)) as reader:
            return convert_messages(reader, signal_map, db, codec)
    except DataValidationError as err:
        raise DataValidationError(f"{path}: {err}") from err
    except LMNError:
        raise
    except Exception as err:  # python-can's readers raise what their parsers raise (struct.error, ValueError...)
        raise DataValidationError(f"{path}: cannot read CAN log: {type(err).__name__}: {err}") from err


def convert_messages(messages, signal_map, db, codec=None) -> tuple[pd.DataFrame, dict]:
    """Decode ``messages`` into one row per tick; returns the table and the adapter's statistics."""
    rows = []
    adapter = TickAdapter(signal_map, db, rows.append, codec=codec)
    for msg in messages:
        adapter.on_message_received(msg)
    adapter.finish()
    return ticks_to_frame(rows, signal_map), dict(adapter.stats)


def ticks_to_frame(ticks, signal_map) -> pd.DataFrame:
    """Rows of our signals, ``t`` rebased to start at 0 on the uniform 10 Hz grid. Leading and trailing ticks that
    miss a signal (before every signal has been seen, after one stops) are dropped; a gap inside is an error that
    names the rows."""
    cols = [c for c in INPUTS + OUTPUTS if c in signal_map.provides]
    missing_cols = [c for c in INPUTS + OUTPUTS if c not in signal_map.provides]
    if missing_cols:
        raise DataValidationError(f"the signal map provides no {missing_cols}: cannot make a drive table")
    data = np.array([[t.sample.get(c, math.nan) for c in cols] for t in ticks], dtype=float).reshape(-1, len(cols))
    good = np.isfinite(data).all(axis=1)
    if not good.any():
        raise DataValidationError("no tick has every signal: is it the right DBC and map for this log?")
    first, last = int(np.argmax(good)), len(good) - int(np.argmax(good[::-1]))
    inner = ~good[first:last]
    if inner.any():
        bad = (np.flatnonzero(inner) + first).tolist()
        raise DataValidationError(f"ticks {bad[:10]}{' ...' if len(bad) > 10 else ''} miss a signal (stale) "
                                  f"inside the drive ({len(bad)} of {last - first})")
    df = pd.DataFrame(data[first:last], columns=cols)
    df.insert(0, "t", np.round(np.arange(len(df)) * SAMPLE_PERIOD, 6))
    return df
