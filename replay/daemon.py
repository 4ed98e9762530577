"""Replay a drive onto a CAN bus.

SOURCE is a CAN log in any format ``can.LogReader`` reads (asc, blf, log, csv, trc, also ``.gz``), or a drive CSV in
online_lmn's schema (recognised by its ``t, slip_fl, ...`` header), which is encoded to frames of our DBC at the
signals' 100 ms cycle, alive counters and CRCs included.

Pacing: the frames' timestamps divided by ``rate`` drive ``can.MessageSync``, which sleeps towards absolute targets
measured from the start of the replay, so lateness does not accumulate over long replays; ``rate=0`` sends as fast
as the bus takes them. ``--loop`` repeats the source, shifting timestamps so time keeps increasing, with a pause of
:data:`LOOP_PAUSE` of frame time between laps: to a receiver each lap is a drive of its own (the end of one and the
start of the next are different moments of the car; a lag history must not reach across). Without it a lap's last
cycle and the next lap's first read as consecutive ticks where the alive counters happened to step on (a drive CSV
of a multiple of 16 rows) and always on a car's log, whose frames are timed.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import can

from online_lmn.canbus.pacing import paced

__all__ = ["ReplayDaemon", "load_source", "is_drive_csv", "missing_rear_slips", "LOOP_PAUSE"]

LOOP_PAUSE = 2.0
"""Seconds of frame time between two laps of ``--loop``: longer than the receiver's gap rules (cycle timing: a
counter period of 16 cycles, 1.6 s; the grid: the longest signal timeout, 250 ms in our DBC), so it starts the lag
history afresh (:attr:`online_lmn.canbus.adapter.Tick.gap`). Paced, it is a pause of ``LOOP_PAUSE / rate`` on the
bus; with ``rate=0`` only the timestamps carry it, which a receiver that stamps frames on receipt does not see."""


def _header(path) -> list[str]:
    from online_lmn.canbus.convert import csv_header
    return csv_header(path) or []


def is_drive_csv(path) -> bool:
    return {"t", "slip_fl", "slip_fr", "steer"} <= set(_header(path))


def missing_rear_slips(path) -> list[str]:
    """The rear slips a drive CSV lacks (our DBC's slip frame carries all four: those go out as not available, SNA,
    which a model of a rear- or all-wheel-drive car on the bus reads as missing: it holds its estimates)."""
    header = set(_header(path))
    return [c for c in ("slip_rl", "slip_rr") if c not in header]


def load_source(path, codec=None, allow_implausible: bool = False) -> list:
    """All frames of a source, in time order (a drive CSV is encoded with our DBC; its values must be plausible
    unless ``allow_implausible``, and values beyond the DBC's ranges are clamped and counted in
    ``codec.clamped``)."""
    from online_lmn.exceptions import DataValidationError
    p = Path(path)
    if not p.exists():
        raise DataValidationError(f"{p}: no such file")
    if is_drive_csv(p):
        from online_lmn.canbus.encode import drive_frames
        from online_lmn.schema import read_drive_csv
        df = read_drive_csv(p, allow_missing_outputs=True, allow_implausible=allow_implausible)
        return list(drive_frames(df, codec))
    from online_lmn.canbus.convert import log_frames, sniff_table
    what = sniff_table(p)
    if what is not None:  # a near-miss drive CSV would otherwise meet python-can's CSV reader ("base 16")
        raise DataValidationError(what)
    return list(log_frames(p))


class ReplayDaemon:
    """Send ``frames`` on ``bus`` at their recorded pace times ``rate``; ``stop()`` (idempotent, thread- and
    signal-safe) ends the replay after the frame in flight.

    Examples
    --------
    >>> import can
    >>> frames = [can.Message(arbitration_id=0x10, data=[k], timestamp=k * 0.001) for k in range(5)]
    >>> with can.Bus(interface="virtual", channel="doc") as bus:
    ...     summary = ReplayDaemon(frames, bus, rate=0).run()
    >>> summary["frames_sent"]
    5
    """

    def __init__(self, frames, bus, rate: float = 1.0, loop: bool = False, progress=None):
        if rate < 0 or not math.isfinite(rate):
            raise ValueError(f"rate must be a finite number >= 0, got {rate}")
        self.frames = frames
        self.bus = bus
        self.rate = rate
        self.loop = loop
        self.progress = progress
        self._stopping = False  # a plain flag, no lock: stop() runs in signal handlers (IdentifierService.stop)
        self.sent = 0
        self.send_errors = 0
        self.worst_lateness = 0.0
        self.loops = 0

    def stop(self) -> None:
        self._stopping = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    def _timeline(self):
        """Frames with timestamps scaled by 1 / rate and shifted per loop so that time keeps increasing, each lap
        :data:`LOOP_PAUSE` after the last."""
        if not self.frames:
            return
        t0 = self.frames[0].timestamp
        span = self.frames[-1].timestamp - t0 + LOOP_PAUSE
        shift = 0.0
        while not self._stopping:
            for f in self.frames:
                ts = f.timestamp - t0 + shift
                if shift:
                    f = can.Message(timestamp=f.timestamp + shift, arbitration_id=f.arbitration_id, data=f.data,
                                    is_extended_id=f.is_extended_id, is_remote_frame=f.is_remote_frame,
                                    is_error_frame=f.is_error_frame, is_fd=f.is_fd, dlc=f.dlc)
                yield ts, f
            self.loops += 1
            if not self.loop:
                return
            shift += span

    def run(self) -> dict:
        """Replay; returns the summary (frames sent, worst lateness in s, duration)."""
        start = time.perf_counter()
        last_progress = start
        total = len(self.frames)
        for target, msg in paced(self._timeline(), self.rate):  # MessageSync, the original frames on the bus
            if self._stopping:
                break
            now = time.perf_counter()
            if self.rate:
                self.worst_lateness = max(self.worst_lateness, now - start - target)
            try:
                self.bus.send(msg)
                self.sent += 1
            except (can.CanError, OSError):
                self.send_errors += 1
            if self.progress is not None and now - last_progress >= 1.0:
                last_progress = now
                self.progress(self.sent, total, now - start)
        return self.summary(time.perf_counter() - start)

    def summary(self, duration: float) -> dict:
        return {"frames_sent": self.sent, "send_errors": self.send_errors, "loops": self.loops,
                "worst_lateness_s": float(self.worst_lateness), "duration_s": duration, "rate": self.rate}
