"""The in-vehicle service: frames -> ticks (:class:`TickAdapter`) -> online identifier -> estimate and status frames.

:class:`IdentifierService` owns no thread and no bus of its own choosing: :meth:`IdentifierService.serve` runs it on
a python-can bus with a ``Notifier`` until asked to stop; :meth:`IdentifierService.process` feeds it frames
directly (conversion of logs, tests, benchmarks).
"""

from __future__ import annotations

import csv
import logging
import math
import time
from pathlib import Path

import can

from ..exceptions import ConfigurationError
from ..online import OnlineIdentifier
from ..schema import KinematicCheck
from .adapter import REJECT_REASONS, Tick, TickAdapter, frame_report
from .database import LMNCodec
from .publish import EST_SIGNALS, estimate_signals, status_signals
from .signal_map import SLIPS

__all__ = ["IdentifierService", "EST_SIGNALS", "check_inputs"]

logger = logging.getLogger(__name__)



class _Recorder:
    """``--record``: one CSV row per published estimate."""

    def __init__(self, path, outputs):
        # line-buffered: each estimate reaches the file at once (a 10 Hz line costs nothing; a crash loses none)
        self.fh = open(path, "w", newline="", encoding="utf-8", buffering=1)  # noqa: SIM115 - closed in close()
        self.outputs = outputs
        self.writer = csv.writer(self.fh)
        self.writer.writerow(["t", "tick", "counter", *outputs, *(f"{o}_mode" for o in outputs),
                              *(f"{o}_flags" for o in outputs), "complete", "stale", "gap"])

    def write(self, tick: Tick, est: dict) -> None:
        vals = ["" if math.isnan(est[o].value) else repr(est[o].value) for o in self.outputs]
        self.writer.writerow([repr(tick.t), tick.index, "" if tick.counter is None else tick.counter, *vals,
                              *(est[o].mode for o in self.outputs), *(est[o].flags for o in self.outputs),
                              int(tick.complete), " ".join(tick.stale), int(tick.gap)])

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.close()


def check_inputs(inputs, signal_map) -> None:
    """A ``ConfigurationError`` naming the model's ``inputs`` that ``signal_map`` does not give: every tick would miss
    them, and the service hold its estimates, never publishing one as valid."""
    missing = [sig for sig in inputs if sig not in signal_map.provides]
    if missing:
        raise ConfigurationError(f"the model reads {', '.join(missing)}, which the signal map {signal_map.name!r} "
                                 f"does not give (it gives {', '.join(sorted(signal_map.provides))})"
                                 + ("; a rear-wheel-drive car's rear slips come from its wheel speeds with [slip] "
                                    'reference = "front"' if {"slip_rl", "slip_rr"} & set(missing) else ""))


class IdentifierService:
    """Decode, tick, estimate, learn, publish.

    Parameters
    ----------
    online : OnlineIdentifier
    signal_map, db
        The signal map and the DBC it reads (ours or a car's).
    codec : LMNCodec, optional
        Our messages (estimates and status are always published in online_lmn's DBC); default ids.
    bus : can.BusABC, optional
        Where estimate and status frames go each tick (none: estimates are only returned / recorded).
    record : path, optional
        CSV of every published estimate.
    state_path : path, optional
        Online state saved here by :meth:`save_state` (periodically and at exit when serving).
    """

    def __init__(self, online: OnlineIdentifier, signal_map, db, codec: LMNCodec | None = None, bus=None,
                 record=None, state_path=None, on_estimate=None):
        check_inputs([sig for sig in online.signals if sig not in online.outputs], signal_map)
        self.online = online
        self.codec = codec or LMNCodec()
        self.bus = bus
        self.state_path = Path(state_path) if state_path else None
        self.on_estimate = on_estimate
        self.adapter = TickAdapter(signal_map, db, self._on_tick, codec=self.codec)
        self.recorder = _Recorder(record, online.outputs) if record else None
        self.counters = {"estimates_published": 0, "send_errors": 0, "ticks_processed": 0}
        self._sigma = {o: math.sqrt(v) for o, v in online.noise_var.items()}
        self._leaf_updates = online.counters_["leaf_updates"]
        self._stopping = False  # a plain flag: stop() runs in signal handlers, where a lock may deadlock (below)
        self._last_estimates: dict = {}
        self._gap_logged, self._gaps_unlogged = -math.inf, 0
        # the decoded signals' kinematics (online_lmn.schema.KinematicCheck), as fit checks a drive's: a map's sign or
        # unit off shows there, and is said once (kinematic_mixup); the ticks' values are taken in batches
        self.kinematics = KinematicCheck()
        self.kinematic_mixup: str | None = None
        self._kinematic_rows: list[tuple] = []

    # ------------------------------------------------------------------ one tick
    def _on_tick(self, tick: Tick) -> None:
        if tick.gap:  # time is missing before this tick that no tick stands for: no lag may reach across it
            self.online.new_drive()
            self._gaps_unlogged += 1
            now = time.monotonic()
            if now - self._gap_logged >= 1.0:  # at most a line a second (a lossy bus may gap every few ticks)
                n, self._gaps_unlogged, self._gap_logged = self._gaps_unlogged, 0, now
                logger.warning("tick %d: a gap before it (the alive counters jumped, or the frames paused): "
                               "the lag history starts afresh (warm-up estimates for %d ticks)%s", tick.index,
                               self.online.max_lag, f"; {n - 1} more gap(s) since the last such line" if n > 1 else "")
        est = self.online.step(tick.sample)
        self._last_estimates = est
        self.counters["ticks_processed"] += 1
        if self.kinematic_mixup is None:
            self._check_kinematics(tick)
        if self.bus is not None:
            self._publish(tick, est)
        if self.recorder is not None:
            self.recorder.write(tick, est)
        self.counters["estimates_published"] += 1
        if self.on_estimate is not None:
            self.on_estimate(tick, est)

    def _check_kinematics(self, tick: Tick) -> None:
        """The tick's signals kept for the kinematic check; every 50 ticks, and before a gap (its acceleration is
        taken from consecutive ticks), they go into it at once and its verdict is taken, said once where it finds a
        mix-up."""
        s, nan = tick.sample, math.nan
        rows = self._kinematic_rows
        if tick.gap and rows:
            self.kinematics.add(*zip(*rows))
            rows.clear()
        slips = [s[c] for c in SLIPS if c in s]
        rows.append((s.get("vx", nan), s.get("ay", nan), s.get("yaw_rate", nan), s.get("steer", nan),
                     sum(slips) / len(slips) if slips else nan))
        if len(rows) >= 50:
            self.kinematics.add(*zip(*rows))
            rows.clear()
            mixup = self.kinematics.verdict()
            if mixup is not None:
                self.kinematic_mixup = mixup
                logger.warning("the decoded signals' kinematics, over %d ticks: %s. Check the signal map's scale, "
                               "unit and sign of those signals: the model's estimates rest on them",
                               self.counters["ticks_processed"], mixup)

    def _publish(self, tick: Tick, est: dict) -> None:
        leaf_updates = self.online.counters_["leaf_updates"]
        values = estimate_signals(est, self.codec)
        status = status_signals(est, tick.stale, self.adapter.stats, leaf_updates - self._leaf_updates, self._sigma,
                                any(self.online.change_.alarm_))
        self._leaf_updates = leaf_updates
        for name, vals in (("LMN_ESTIMATE", values), ("LMN_STATUS", status)):
            try:
                self.bus.send(self.codec.encode(name, vals, counter=tick.index))
            except (can.CanError, OSError) as err:  # a full queue or a bus-off must not stop the estimates
                self.counters["send_errors"] += 1
                logger.warning("cannot send %s: %s", name, err)

    @property
    def last_modes(self) -> dict[str, str]:
        """Each output's mode at the last tick (read by the status line, not built every tick)."""
        return {o: e.mode for o, e in self._last_estimates.items()}

    # ------------------------------------------------------------------ drivers
    def process(self, messages) -> None:
        """Feed frames directly (no bus, no thread), then emit what is pending."""
        self.adapter.feed(messages)

    def serve(self, bus, *, state_interval: float = 30.0, max_ticks: int | None = None, ready=None,
              warn_after: float = 5.0, where: str = "the bus", status=None, status_interval: float = 1.0) -> None:
        """Listen on ``bus`` (a python-can ``Notifier`` thread) until :meth:`stop` or ``max_ticks`` ticks; flush
        cycles whose deadline passed on a silent bus; save the state every ``state_interval`` s and at the end.
        Warns (once each) when no frame has arrived after ``warn_after`` s, and when frames arrive but none
        decodes (the wrong bus, DBC, map or frame ids). ``status(stats)`` is called every ``status_interval`` s (a
        terminal's status line)."""
        notifier = can.Notifier(bus, [self.adapter], timeout=0.05)
        last_save = t_start = last_status = time.monotonic()
        warned = set()
        if ready is not None:
            ready()
        try:
            while True:
                time.sleep(0.02)
                if self._stopping:  # (set by stop(), as Event.wait(0.02) was: see there)
                    break
                self.adapter.flush()
                st = self.adapter.stats
                if status is not None and time.monotonic() - last_status >= status_interval:
                    last_status = time.monotonic()
                    status(self.stats())
                if time.monotonic() - t_start >= warn_after:
                    if st["frames"] == 0 and "silent" not in warned:
                        warned.add("silent")
                        logger.warning("no CAN frame received on %s in %.0f s: is it the right interface and "
                                       "channel, and is anything sending?", where, warn_after)
                    elif st["frames"] >= 20 and st["decoded"] == 0 and "undecoded" not in warned:
                        warned.add("undecoded")
                        logger.warning("%d frames received on %s, none decoded (%d of unknown ids, %d rejected, %d "
                                       "on another channel than the map's %s): the right DBC, signal map and frame "
                                       "ids?", st["frames"], where, st["unknown"],
                                       sum(st[f"rejected_{r}"] for r in REJECT_REASONS), st["other_channel"],
                                       self.adapter.channel)
                if max_ticks is not None and self.counters["ticks_processed"] >= max_ticks:
                    break
                if self.state_path and time.monotonic() - last_save >= state_interval:
                    self.save_state()
                    last_save = time.monotonic()
        finally:
            notifier.stop()
            self.adapter.stop()
            self.save_state()

    def stop(self) -> None:
        """Ask :meth:`serve` to return (idempotent; safe from another thread and from a signal handler). A plain
        attribute, not a ``threading.Event``: ``Event.set`` takes the lock that ``Event.wait`` holds on its way in
        and out, and a handler runs in the main thread, which is then the waiter: SIGTERM landing there deadlocked
        the service (it took a ``kill -9``; seen once in the suite's real-log test over ``udp_multicast``)."""
        self._stopping = True

    def save_state(self) -> None:
        if self.state_path is not None:
            with self.adapter.exclusive():  # the notifier thread must not step the identifier while we copy it
                self.online.save(self.state_path)

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()

    def stats(self) -> dict:
        """Frames seen, decoded, rejected by reason, ticks and estimates; the online identifier's counters."""
        report = frame_report(self.adapter.stats)
        return {**report, **self.counters, "identifier": dict(self.online.counters_),
                "clamped_on_encode": self.codec.clamped, "kinematics": self.kinematic_mixup}
