"""Decoded frames to 10 Hz ticks, two ways (the signal map's ``timing``); see :mod:`online_lmn.canbus.adapter`.

:class:`CycleAssembler` (``cycle``, our DBC): a tick is one alive-counter cycle; staleness counts cycles.
:class:`GridAssembler` (``resample``, a car's DBC): ticks on a 100 ms grid of frame time; staleness counts seconds.

Both call ``emit(t, sample, stale, complete, counter, gap)`` for every tick, in order. A signal without a fresh value
is held until its timeout, then stale (NaN in the sample, named in ``stale``). A fresh NaN (marked invalid by its
validity bit, or sent as not available) is no measurement: NaN in the sample (not stale: its frames arrive), and
held as NaN; on the grid, a tick whose frames of a signal were all NaN. ``gap`` marks a tick that does not
follow the one before it: an unknown stretch of time is missing in between, which no tick stands for, so no lag
history may reach across it:

- cycle timing: the alive counters of consecutive cycles jump beyond the tolerated step (``max_delta``, AUTOSAR E2E's
  MaxDeltaCounter; every input message's frames lost for longer, or the bus silent, which the decoder also counts as a
  wrong sequence). A step within the tolerance is cycles lost whole (every input frame of them): one tick is emitted
  for each, with no fresh value (held until the timeout, then stale), so the ticks stay one per 100 ms cycle. A
  silence of a whole number of counter periods (16 cycles, 1.6 s) shows the counters in step again, which they
  cannot tell (E2E leaves that to a timeout): so frame time pausing for longer than a counter period between two
  cycles is a gap too. Staleness still counts cycles, not seconds, so a replay at any speed from 1/16 of real time
  up gives the same ticks (a slower one pauses longer than a counter period between every two cycles);
- grid timing: no frame of the map's for longer than the longest signal timeout, after which every signal would be
  stale: the grid starts anew at the next frame, its first tick marked, rather than emitting a stale tick for every
  100 ms of the pause, which would all reach the bus in one burst when the frames return (a 30-s pause: 300 ticks,
  600 frames of estimates and status at once). A shorter pause gives held and stale ticks as the timeouts run out.

Frame time going back by more than that, with either timing (two logs joined, a clock reset), is a gap too: on the
grid every frame until time caught up again went into one tick (a 60-s log joined to itself converted to the first
copy's ticks and one more, the mean of the whole second copy).

No I/O, no locks: the adapter holds the lock around every call.
"""

from __future__ import annotations

import math
import time

from .e2e import COUNTER_MODULO, MAX_DELTA_COUNTER

__all__ = ["CycleAssembler", "GridAssembler"]


class _Cycle:
    __slots__ = ("counter", "t", "wall", "frames")

    def __init__(self, counter, t, wall):
        self.counter, self.t, self.wall, self.frames = counter, t, wall, {}


class CycleAssembler:
    """A tick per cycle: complete when every required message with the cycle's counter value has arrived, emitted
    then; an incomplete one when a newer cycle completes, when a frame two or more cycles newer arrives, or when
    its wall-clock deadline passes (:meth:`flush`, for a silent bus). Cycles lost whole within ``max_delta`` and
    jumps beyond it: the module's docstring."""

    def __init__(self, signals, required, timeout: dict, cycle_time: dict, wall_deadline: float, emit,
                 max_delta: int = MAX_DELTA_COUNTER, period: float = 0.1):
        self.signals, self.required = list(signals), frozenset(required)
        self.timeout, self.cycle_time = timeout, cycle_time
        self.wall_deadline, self.emit, self.max_delta = wall_deadline, emit, int(max_delta)
        # frame time between two cycles beyond which the counters cannot tell: a counter period, and half a cycle
        # (16 cycles lost whole put the next 1.7 s after the last; a replay at 1/16 of real time, 1.6 s)
        self.pause = (COUNTER_MODULO + 0.5) * period
        self.reset()

    def reset(self) -> None:
        self._pending: dict[int, _Cycle] = {}
        self._value = {s: math.nan for s in self.signals}
        self._value_tick = {s: -(10 ** 9) for s in self.signals}
        self._tick = 0
        self._last = None  # the last emitted cycle's (counter, frame time)

    def add(self, message: str, values: dict, counter: int, t: float) -> None:
        cyc = self._pending.get(counter)
        if cyc is not None and message in cyc.frames:  # that counter value's cycle is 16 cycles old: close it
            self._emit_up_to(cyc)
            cyc = None
        if cyc is None:
            # frames two or more cycles newer close the cycles they overtake
            for c in list(self._pending):
                if (counter - c) % COUNTER_MODULO >= 2:
                    self._emit(self._pending.pop(c), complete=False)
            cyc = self._pending[counter] = _Cycle(counter, t, time.monotonic())
        cyc.frames[message] = values
        if len(cyc.frames) == len(self.required):
            self._emit_up_to(cyc)

    def flush(self, now: float) -> int:
        """Emit pending cycles whose wall-clock deadline has passed; returns how many."""
        n = 0
        for c in list(self._pending):
            cyc = self._pending.get(c)
            if cyc is not None and now - cyc.wall >= self.wall_deadline:
                self._emit_up_to(cyc)
                n += 1
        return n

    def finish(self) -> None:
        """End of a recording: emit what is pending."""
        if self._pending:
            self._emit_up_to(list(self._pending.values())[-1])

    def _emit_up_to(self, cyc: _Cycle) -> None:
        """Emit every pending cycle older than ``cyc`` (incomplete), then ``cyc`` itself."""
        for c in list(self._pending):
            other = self._pending.pop(c)
            self._emit(other, complete=len(other.frames) == len(self.required))
            if other is cyc:
                break

    def _emit(self, cyc: _Cycle, complete: bool) -> None:
        gap = False
        if self._last is not None:
            counter, t = self._last
            step = (cyc.counter - counter) % COUNTER_MODULO
            # beyond the tolerance (0: a whole counter period, the same counter again); a pause of a counter period,
            # the counters in step again; time going back (two logs joined)
            gap = not 1 <= step <= self.max_delta or abs(cyc.t - t) > self.pause
            if not gap:  # cycles lost whole (a step of 2 ..): a tick each, without fresh values
                for i in range(1, step):
                    self._emit_one(_Cycle((counter + i) % COUNTER_MODULO, t + (cyc.t - t) * i / step, None), False,
                                   False)
        self._emit_one(cyc, complete, gap)

    def _emit_one(self, cyc: _Cycle, complete: bool, gap: bool) -> None:
        self._last = (cyc.counter, cyc.t)
        k = self._tick
        fresh = {}
        for values in cyc.frames.values():
            fresh.update(values)
        sample, stale = {}, []
        for s in self.signals:
            if s in fresh:
                self._value[s] = fresh[s]
                self._value_tick[s] = k
                sample[s] = fresh[s]
            elif (k - self._value_tick[s]) * self.cycle_time[s] <= self.timeout[s] + 1e-9:
                sample[s] = self._value[s]  # held within the timeout
            else:
                sample[s] = math.nan
                stale.append(s)
        self._tick += 1
        self.emit(cyc.t, sample, tuple(stale), complete, cyc.counter, gap)


class GridAssembler:
    """Ticks at t0 + k 100 ms of frame time: tick k holds the frames in (t_k - 0.1 s, t_k], each signal reduced by
    ``reduce`` (``"mean"`` or ``"last"``); emitted when the first frame after its end arrives."""

    def __init__(self, signals, timeout: dict, reduce: str, period: float, emit):
        self.signals, self.timeout, self.mean, self.period, self.emit = list(signals), timeout, reduce == "mean", \
            period, emit
        self.pause = max((timeout[s] for s in self.signals), default=0.0)  # beyond it, every signal is stale
        self.reset()

    def reset(self) -> None:
        self._value = {s: math.nan for s in self.signals}
        self._value_time = {s: -math.inf for s in self.signals}
        self._acc = {s: [0.0, 0, math.nan, 0] for s in self.signals}  # sum, count, last value, count of NaN
        self._t_next = None
        self._gap = False  # the next tick follows a pause, or time went back

    def add(self, values: dict, t: float) -> None:
        if self._t_next is None:
            self._t_next = t + self.period
        elif t > self._t_next + self.pause or t < self._t_next - self.period - self.pause:
            # a pause: a new grid, not a burst of stale ticks when the frames return; or time going back (two logs
            # joined, a clock reset), whose frames would all have gone into the current tick
            self._emit(self._t_next)
            self._t_next, self._gap = t + self.period, True
        while t > self._t_next:
            self._emit(self._t_next)
            self._t_next += self.period
        for name, v in values.items():
            acc = self._acc[name]
            if math.isfinite(v):
                acc[0] += v
                acc[1] += 1
                acc[2] = v
            else:  # no measurement: the tick's value if no frame in its interval has one
                acc[3] += 1
            self._value_time[name] = t

    def finish(self) -> None:
        """End of a recording: emit the last, partial interval."""
        if self._t_next is not None and any(a[1] or a[3] for a in self._acc.values()):
            self._emit(self._t_next)
            self._t_next += self.period

    def _emit(self, t: float) -> None:
        sample, stale = {}, []
        for s in self.signals:
            acc = self._acc[s]
            if acc[1] or acc[3]:
                v = (acc[0] / acc[1] if self.mean else acc[2]) if acc[1] else math.nan
                self._value[s] = v
                acc[0], acc[1], acc[3] = 0.0, 0, 0
                sample[s] = v
            elif t - self._value_time[s] <= self.timeout[s] + 1e-9:
                sample[s] = self._value[s]
            else:
                sample[s] = math.nan
                stale.append(s)
        gap, self._gap = self._gap, False
        self.emit(t, sample, tuple(stale), True, None, gap)
