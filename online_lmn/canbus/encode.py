"""A drive table (our schema) as frames of our DBC: what a car running online_lmn's messages would put on the bus.

Each row is one 100 ms cycle: LMN_WHEEL_SLIP, LMN_STEERING and LMN_MOTION, sharing the alive counter (row number
modulo 16), 1 ms apart. A NaN measured output is sent with its validity bit 0. A NaN slip, and the rear slips of a
table without them (a front-wheel-drive car's), are sent as not available (the DBC's ``SNA``), which the receiver
reads as missing; the other slips of the frame stay measured. A NaN steering angle is sent as ``SNA`` too (until
2026-12-25 its frame was dropped: the receiver held the last angle as measured until the timeout, counted the next
frame's counter jump as frames lost, and completed the cycle only when the next one came).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .database import LMNCodec

__all__ = ["drive_frames", "quantised_drive"]

_SLIP = (("SLIP_FL", "slip_fl"), ("SLIP_FR", "slip_fr"), ("SLIP_RL", "slip_rl"), ("SLIP_RR", "slip_rr"))
_MOTION = (("VX", "vx"), ("AY", "ay"), ("YAW_RATE", "yaw_rate"))


def drive_frames(df: pd.DataFrame, codec: LMNCodec | None = None, t0: float | None = None):
    """Yield the frames of a drive, timestamps ``t0 + t`` (default: the table's own ``t``)."""
    codec = codec or LMNCodec()
    cols = {c: df[c].to_numpy(dtype=float) if c in df.columns else np.full(len(df), 0.0 if c == "t" else np.nan)
            for c in ("t", "slip_fl", "slip_fr", "slip_rl", "slip_rr", "steer", "vx", "ay", "yaw_rate")}
    base = 0.0 if t0 is None else t0
    for k in range(len(df)):
        t = float(base + cols["t"][k])
        counter = k % 16
        slips = {sig: v if math.isfinite(v) else math.nan for sig, col in _SLIP for v in (cols[col][k],)}
        yield codec.encode("LMN_WHEEL_SLIP", slips, counter, t)  # (NaN: not available)
        steer = cols["steer"][k]
        yield codec.encode("LMN_STEERING", {"STEER": steer if math.isfinite(steer) else math.nan}, counter, t + 0.001)
        motion = {}
        for sig, col in _MOTION:
            v = cols[col][k]
            ok = math.isfinite(v)
            motion[sig] = v if ok else 0.0
            motion[f"{sig}_VALID"] = int(ok)
        yield codec.encode("LMN_MOTION", motion, counter, t + 0.002)


def quantised_drive(df: pd.DataFrame, codec: LMNCodec | None = None) -> pd.DataFrame:
    """The drive as the receiver decodes it: every signal rounded to its DBC resolution (and range)."""
    codec = codec or LMNCodec()
    out = df.copy()
    for msg, pairs in (("LMN_WHEEL_SLIP", _SLIP[:2]), ("LMN_STEERING", (("STEER", "steer"),)),
                       ("LMN_MOTION", _MOTION)):
        for sig, col in pairs:
            out[col] = [codec.quantise(msg, sig, v) if math.isfinite(v) else v for v in df[col].to_numpy(float)]
    return out
