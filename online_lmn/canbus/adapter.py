"""The python-can listener that turns decoded frames into 10 Hz ticks of our signals.

Two timings, chosen by the signal map:

``cycle`` (our own DBC)
    Every input message carries an alive counter; a tick is one 100 ms cycle: it is complete when the slip,
    steering and motion frames with the same counter value have arrived, and it is emitted then. An incomplete cycle
    is emitted (with what it has) when a newer cycle completes, when a frame two or more cycles newer arrives, or,
    on a silent bus, when its wall-clock deadline passes (:meth:`TickAdapter.flush`). A cycle lost whole (every input
    frame of it; the counters step by 2) still gets its tick, with no fresh value. Staleness counts cycles, not
    seconds, so a replay at any speed (from 1/16 of real time up: :mod:`~online_lmn.canbus.ticks`) gives the same
    ticks, hence the same estimates, as one in real time (this matters on ``udp_multicast``, which stamps frames on
    receipt).
``resample`` (a car's DBC, frames at their own rates)
    Ticks follow the frames' timestamps on a 100 ms grid from the first relevant frame: tick k holds the frames in
    (t_k - 0.1 s, t_k], each signal reduced to one value by the map's ``reduce``: ``mean`` (default: averages the
    ~8 frames of an 83 Hz signal, which lowers their noise and is what a 10 Hz sampler with an anti-alias filter
    would see) or ``last`` (the latest frame, a plain sample-and-hold). A tick is emitted when the first frame
    after its end arrives.

A signal with no fresh value in a tick keeps its last value until its timeout (the DBC's ``GenSigTimeoutTime``,
else 2.5 cycle times of its message, else 250 ms); after that it is *stale*: NaN in the tick's sample, which the
online identifier treats as a missing input (estimates held, no update) or a missing measurement (virtual sensor).
A tick after a gap that no tick stands for (the counters jumping beyond the tolerated step, frame time pausing for
longer than the counters can tell: :mod:`~online_lmn.canbus.ticks`) is marked (:attr:`Tick.gap`, counted in
``gaps``): the service starts the learner's lag history afresh there, ``convert`` cuts the drive there.

Frames of the map's messages on another channel than the one read (the map's ``[bus] channel``, else the first that
carries them: a log of several buses) are counted (``other_channel``) and dropped, with a log line. Bad frames never
raise: unknown ids are counted and dropped after one dictionary lookup; wrong length, undecodable
payloads, out-of-range values, a wrong counter step or CRC are counted by reason and logged at most once per second
per reason. ``frames == decoded + unknown + own + not_data + other_channel + sum(rejected)`` holds at all times.
Of the frames on our output ids (``own``: ``udp_multicast`` echoes ours back), those that are not ours (their E2E CRC
fails: another node sends on the id, where ours would collide with it) are counted (``own_id_collisions``) and
logged, at most once a second: move ours with ``--frame-id``.

The parts: :class:`~online_lmn.canbus.decode.FrameDecoder` (frame -> values or a rejection, pure),
:mod:`~online_lmn.canbus.ticks` (values -> ticks, one assembler per timing) and :class:`TickAdapter` here, the
python-can ``Listener`` that joins them and owns the counting, the rate-limited logging and the lock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import can

from ..exceptions import ConfigurationError
from ..schema import SAMPLE_PERIOD
from .decode import REJECT_REASONS, FrameDecoder
from .signal_map import SignalMap
from .ticks import CycleAssembler, GridAssembler

__all__ = ["Tick", "TickAdapter", "REJECT_REASONS", "frame_report"]

logger = logging.getLogger(__name__)

TICK_PERIOD = SAMPLE_PERIOD


@dataclass(frozen=True)
class Tick:
    """One 10 Hz tick: our signals' values (NaN: stale, missing or marked invalid)."""

    index: int
    t: float  #: frame time of the tick: the cycle's first frame (cycle) or the grid point (resample)
    sample: dict
    stale: tuple
    complete: bool = True  #: cycle timing: all input frames of the cycle arrived
    counter: int | None = None  #: cycle timing: the alive counter of the cycle
    #: the tick does not follow the one before it (alive counters jumped beyond the tolerated step; frame time paused
    #: for longer than a counter period, on the grid longer than the signals' timeouts; or went back): an unknown
    #: stretch of time is missing, so no lag history may reach across it (:mod:`online_lmn.canbus.ticks`)
    gap: bool = False


def frame_report(stats: dict) -> dict:
    """An adapter's flat ``stats`` in the one layout ``serve`` and ``convert`` report: ``frames`` (counts,
    ``rejected`` by reason, ``rejected_total``, ``lost``, errors) and ``ticks``."""
    st = dict(stats)
    rejected = {r: st.pop(f"rejected_{r}") for r in REJECT_REASONS}
    frames = {k: st.pop(k) for k in ("frames", "decoded", "unknown", "own", "own_id_collisions", "not_data",
                                     "other_channel")}
    frames.update(rejected=rejected, rejected_total=sum(rejected.values()), lost=st.pop("frames_lost"),
                  recv_errors=st.pop("recv_errors"), sink_errors=st.pop("sink_errors"),
                  internal_errors=st.pop("internal_errors"))
    return {"frames": frames, "ticks": st}


class TickAdapter(can.Listener):
    """Decode configured frames with cantools and emit :class:`Tick` objects through ``on_tick``.

    Parameters
    ----------
    signal_map : SignalMap
    db : cantools Database
        The DBC the map reads.
    on_tick : callable(Tick)
        Called from the thread that delivers the frames (the notifier's), under the adapter's lock. Its
        failures are counted (``sink_errors``) and logged apart from rejected frames.
    codec : LMNCodec, optional
        Our own messages' codec: needed for ``cycle`` timing (alive counters and CRCs of our input messages) and
        to recognise our own output frames (``udp_multicast`` echoes a sender's frames back to it).
    log_interval : float
        Least seconds between two log lines about the same kind of rejected frame.
    wall_deadline : float
        Cycle timing: seconds of wall clock after which a pending cycle is emitted on a silent bus (:meth:`flush`).
    """

    def __init__(self, signal_map: SignalMap, db, on_tick, codec=None, log_interval: float = 1.0,
                 wall_deadline: float = 0.25):
        self.map = signal_map
        self.on_tick = on_tick
        self.codec = codec
        self.log_interval = log_interval
        self.wall_deadline = wall_deadline
        self._lock = threading.RLock()
        self.stats = {"frames": 0, "decoded": 0, "unknown": 0, "own": 0, "own_id_collisions": 0, "not_data": 0,
                      **{f"rejected_{r}": 0 for r in REJECT_REASONS},
                      "other_channel": 0,
                      "frames_lost": 0, "recv_errors": 0, "sink_errors": 0, "internal_errors": 0, "ticks": 0,
                      "incomplete_cycles": 0, "stale_signals": 0, "gaps": 0}
        self._last_log: dict[str, float] = {}
        self._since_log: dict[str, int] = {}
        self._stopped = False
        self.cycle_timing = signal_map.timing == "cycle"
        if self.cycle_timing and codec is None:
            raise ConfigurationError("cycle timing needs online_lmn's own DBC codec (alive counters and CRCs)")
        self.decoder = FrameDecoder(signal_map, db, codec, TICK_PERIOD)
        self._decode = self.decoder.decode
        self._handled = frozenset(self.decoder.handlers)
        if self.cycle_timing and self.decoder.without_counters:
            # a cycle is the frames sharing an alive counter: without counters there are none
            raise ConfigurationError(
                f"{signal_map.path or signal_map.name}: [bus] timing = \"cycle\" needs alive counters, but "
                f"message(s) {self.decoder.without_counters} have none (a car's DBC): use timing = \"resample\"")
        signals = sorted(signal_map.provides)
        if self.cycle_timing:
            self.assembler = CycleAssembler(signals, self.decoder.messages, self.decoder.timeout,
                                            self.decoder.cycle_time, wall_deadline, self._deliver,
                                            signal_map.max_delta_counter, TICK_PERIOD)
        else:
            self.assembler = GridAssembler(signals, self.decoder.timeout, signal_map.reduce, TICK_PERIOD,
                                           self._deliver)
        self._tick_index = 0
        # the channel read (the map's, else the first that carries its messages) and the map's messages seen on
        # others: frames per channel
        self.channel = signal_map.channel
        self.other_channels: dict[str, int] = {}

    def reset_timing(self) -> None:
        """Forget pending cycles, the resampling grid, the last values and counters (e.g. before a new drive)."""
        with self._lock:
            self.decoder.reset()
            self.assembler.reset()
            self._tick_index = 0

    # ------------------------------------------------------------------ python-can Listener
    def on_message_received(self, msg: can.Message) -> None:
        if self._stopped:  # python-can's Listener contract: no new messages after stop()
            return
        try:
            with self._lock:
                self._receive(msg)
        except Exception as exc:  # never let a frame take the notifier thread down
            self.stats["internal_errors"] += 1
            self._report("internal", f"{type(exc).__name__}: {exc}")

    def on_error(self, exc: Exception) -> None:
        """Errors of ``bus.recv`` itself (e.g. a malformed ``udp_multicast`` datagram): counted, logged, survived."""
        self.stats["recv_errors"] += 1
        self._report("recv_error", f"{type(exc).__name__}: {exc}")

    def stop(self) -> None:
        """Stop handling frames (idempotent)."""
        self._stopped = True

    def exclusive(self):
        """``with adapter.exclusive(): ...``: no frame is handled and no tick delivered meanwhile (e.g. while the
        tick sink's state is saved from another thread)."""
        return self._lock

    # ------------------------------------------------------------------ the frame path
    def _receive(self, msg: can.Message) -> None:
        st = self.stats
        st["frames"] += 1
        if msg.arbitration_id not in self._handled:  # most of a car's bus: counted without a call (10 % of the rate)
            if msg.arbitration_id not in self.decoder.own_ids or msg.is_extended_id:
                st["unknown"] += 1
                return
            st["own"] += 1
            if not self.decoder.ours(msg):
                st["own_id_collisions"] += 1
                name = self.decoder.own_message(msg.arbitration_id)
                self._report("own_id_collision", f"0x{msg.arbitration_id:X}, our {name}'s id, carries another node's "
                                                 f"frames on this bus: ours collide with them there (move ours: "
                                                 f"--frame-id {name}=<an id free on this bus>)", "frame")
            return
        if msg.channel is not None and str(msg.channel) != self.channel:  # (a log of several buses)
            if self.channel is None:
                self.channel = str(msg.channel)
            else:
                other = str(msg.channel)
                st["other_channel"] += 1
                self.other_channels[other] = self.other_channels.get(other, 0) + 1
                self._report("other_channel", f"0x{msg.arbitration_id:X} on channel {other}: only channel "
                                              f"{self.channel}'s frames are read ([bus] channel in the map)")
                return
        out = self._decode(msg)
        kind = out.__class__
        if kind is str:  # "not_data", or an extended id that shares a handled standard id
            st[out] += 1
        elif kind is tuple:
            message, values, counter, lost = out
            st["frames_lost"] += lost
            st["decoded"] += 1
            if self.cycle_timing:
                self.assembler.add(message, values, counter, msg.timestamp)
            else:
                self.assembler.add(values, msg.timestamp)
        else:
            st["frames_lost"] += out.lost
            st[f"rejected_{out.reason}"] += 1
            self._report(out.reason, out.detail)

    def _report(self, reason: str, detail: str, what: str = "rejected frame") -> None:
        """Rate-limited log line: at most one per ``log_interval`` per reason, with the count since the last."""
        now = time.monotonic()
        self._since_log[reason] = self._since_log.get(reason, 0) + 1
        if now - self._last_log.get(reason, -math.inf) >= self.log_interval:
            n = self._since_log[reason]
            logger.warning("%s (%s): %s%s", what, reason, detail, f" (+{n - 1} more)" if n > 1 else "")
            self._last_log[reason] = now
            self._since_log[reason] = 0

    # ------------------------------------------------------------------ ticks
    def flush(self, now: float | None = None) -> int:
        """Emit pending cycles whose wall-clock deadline has passed (call periodically on a live bus); returns
        how many ticks were emitted."""
        if not self.cycle_timing:
            return 0
        with self._lock:
            return self.assembler.flush(time.monotonic() if now is None else now)

    def finish(self) -> None:
        """End of a recording: emit what is still pending (the last cycle, or the last partial grid interval)."""
        with self._lock:
            self.assembler.finish()

    def feed(self, messages) -> None:
        """A recording: every frame of ``messages`` (e.g. a ``can.LogReader``) in turn, then :meth:`finish`. The
        one offline path through the adapter (``convert``, the service without a bus, the tests)."""
        receive = self.on_message_received
        for msg in messages:
            receive(msg)
        self.finish()

    def _deliver(self, t: float, sample: dict, stale: tuple, complete: bool, counter, gap: bool = False) -> None:
        tick = Tick(self._tick_index, t, sample, stale, complete, counter, gap)
        self._tick_index += 1
        self.stats["ticks"] += 1
        self.stats["stale_signals"] += len(stale)
        self.stats["gaps"] += gap
        if not complete:
            self.stats["incomplete_cycles"] += 1
        try:
            self.on_tick(tick)
        except Exception as exc:  # the sink's failure (estimate, publish, record): not a frame's; counted apart
            self.stats["sink_errors"] += 1
            now = time.monotonic()
            if now - self._last_log.get("sink", -math.inf) >= self.log_interval:
                logger.error("tick %d: the tick sink failed: %s: %s", tick.index, type(exc).__name__, exc,
                             exc_info=logger.isEnabledFor(logging.DEBUG))
                self._last_log["sink"] = now

    @property
    def frame_ids(self) -> set[int]:
        return set(self.decoder.handlers)

    def handler_names(self) -> dict[int, str]:
        return {fid: h.name for fid, h in self.decoder.handlers.items()}
