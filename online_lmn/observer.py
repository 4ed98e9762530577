"""Virtual sensors corrected by the measured ay's network residual: the yaw rate's with a fixed prior, reported; vx's
with a variance that grows while its sensor is out, fed back.

While the yaw-rate sensor is out and ay is measured, the ay network of the ``extended`` preset, which reads the
yaw rate of the same tick (``yaw_rate(k)``, ``vx(k)*yaw_rate(k)``: ``ay = dvy/dt + vx r``), is a measurement model
of the yaw rate: fed the virtual sensor's estimate ``r_hat``, it predicts ay, and what the working ay sensor says
beyond that prediction is evidence that ``r_hat`` is off. The estimate is corrected by one scalar Kalman update
with a fixed prior:

    e = ay(k) - f_ay(r_hat),    h = d f_ay / d r (at r_hat),    K = P h / (h^2 P + R),    r = r_hat + K e

- ``P``: the variance of the uncorrected virtual sensor's error, its mean square on the training drive
  (:attr:`VehicleIdentifier.virtual_sensor_var_ <online_lmn.identifier.VehicleIdentifier>`);
- ``R``: the variance of the ay network's one-step residual on the training drive (``noise_var_``);
- ``f_ay`` and ``h`` from the ay network evaluated at ``r_hat +- EPS`` (central difference; ``f_ay(r_hat)`` is the
  mean of the two, exact to ``O(EPS^2)``), so that the offline free run (:mod:`online_lmn.freerun`) and the online
  tick (:mod:`online_lmn.tick`) compute the same value from the same formula.

Nothing is tuned: ``P`` and ``R`` are the two error variances the fit measures. The update takes the share
``K h = h^2 P / (h^2 P + R)`` of what the ay residual implies; on development drives of seed 1000 (front-wheel-drive
car) its median was 0.04 on ``default``, 0.05 on ``city`` and 0.11 on ``limit`` (10-90 %: 0.03-0.05, 0.01-0.10,
0-0.14): a well-fitted virtual sensor (small ``P``) is corrected a little, one whose training error was large more,
and where ay hardly depends on the yaw rate (``h`` small) not at all. The correction is evaluated at
the estimate already held inside the envelope and kinematic band (:mod:`online_lmn.envelope`), and the corrected
value is held inside them again: it is flagged implausible (and not valid) where that second saturation binds, since
that is the value published; an uncorrected estimate saturated but pulled back inside by the working sensor is not.

**The yaw rate's correction is reported, never fed back.** The virtual sensor's state (the past estimates its
network and the measurement model read) stays the uncorrected run, so the published value is a stable run plus a
bounded, non-recursive correction, and cannot diverge. Fed back, the update turns into an inverse of the ay network
in the yaw rate, whose zeros become the loop's poles: on the development drives it was better (-4.1 % in the
geometric mean, 89 of 100 within half the single-track model), but on the simulator's ``limit`` drive of seed 1 with
the previous release's yaw-rate regressors it tripled the error (0.031 -> 0.100 rad/s; 0.027 -> 0.082 on the
training drive itself), and on one check drive of ``bench/virtual_sensor.py`` it ran between its bounds
(0.021 -> 0.64).

Its limit: the measurement model reads the uncorrected history's past yaw rates, which carry the same error, and
the update puts all of ay's residual on the current one. A yaw-rate network whose leaves are all off by 0.005 rad/s
(the simulator's ``default`` drive of seed 3; its lags build that up to an RMSE of 0.0125 rad/s) is corrected to
0.0080; one off by 0.02 (RMSE 0.050) is made worse (0.067). A model that far off is not what the fit produces,
but the update is a correction of small errors, not a rescue of a wrong model.

Why not ay. The converse, ay's virtual sensor corrected by the yaw-rate network's residual, has a weak
measurement model (ay enters the yaw rate's network divided by vx) whose residual is mostly its own model error.
On the development drives (seeds 1000-1009 of both cars and every scenario, 100 drives):

- the yaw rate corrected: its virtual sensor 1.9 % lower in the geometric mean, 88 of 100 within half the
  single-track model's error against 80 uncorrected; friction-drop (``drift``) drives 6 % (rear-wheel drive) and
  4 % (front) lower, ``highway`` and ``default`` 0-4 %, the rear-wheel-drive car's ``limit`` 1.9 % higher. Scaling
  ``P`` by 0.5 or 2 gave -1.5 and -0.8 %;
- ay corrected so (fed back), with ``P`` scaled by 0.1, 0.3 and 1: +0.5, +2.5 and +8.3 %.

On the check drives nobody tuned on (seeds 0-19 of ``bench/virtual_sensor.py``), the yaw rate's virtual sensor is
1.3 % lower, within half the single-track model on 68 of 81 tyre-saturating drives against 65, none worse by more
than 21 %.

**vx: fed back, its variance growing from the dropout and capped.** The ay network reads ``vx(k)*yaw_rate(k)``
too: in a turn the working ay sensor says how fast the car goes. vx's virtual sensor drifts (its error
integrates: a one-step bias of a few mm/s a tick can be a metre per second within a minute), so a correction reported
against the uncorrected history would start from the whole drift again at every tick. Its corrected estimate is
fed back (the run's and the online learner's history hold it), and the update is a scalar Kalman filter of the
error instead of a step with a fixed prior:

    P(k) = min(P(k-1) + q, P_max)    (P = 0 while the sensor is measured, and at a new drive)
    K = P h / (h^2 P + R),    vx = vx_hat + K e,    P(k) <- (1 - K h) P(k)

- ``q``: the vx network's one-step residual variance (``noise_var_["vx"]``), how much the error of a free run can
  grow in a tick;
- ``P_max``: the mean square of the uncorrected virtual sensor's error on the training drive
  (``virtual_sensor_var_["vx"]``, the yaw rate's fixed prior above); ``R`` and ``e`` as above;
- ``h``: the sensitivity of ay's network to a shift of *every* vx it reads (``vx(k)``, ``vx(k-1)``, its partition
  too), not of ``vx(k)`` alone: a drift is common to the estimate and the fed-back history. Through the terms of
  both ticks the network weighs the two against each other, and ``vx(k)`` alone is no measure of it: over the turns
  (``|r| > 0.05 rad/s``) of the test parts of three drives (seed 3 ``default``, 1206 ``limit`` of the
  rear-wheel-drive car, 1207 ``city``), the median same-tick sensitivity was ``-0.15 r``, ``0.16 r`` and ``0.75 r``
  where the shift's was ``0.44 r``, ``0.45 r`` and ``0.62 r`` (the physical ``ay = vx r`` gives ``r``; the measured
  ay lags take the rest). With the same-tick ``h``, a vx network whose leaves were off by 5 mm/s a tick was made
  worse (0.71 -> 1.00 m/s on the test part of seed 3 ``default``); with the shift's it is halved (0.37).

Nothing is tuned. The cap is what makes it pay on gentle driving: uncapped, ``P`` grows through a long straight
and the next gentle turn takes nearly all of ay's residual (its model error, not vx's) as vx's error. On the
development drives (seeds 1206-1215, both cars, every scenario, 100 drives), against the uncorrected virtual
sensor (geometric means; drives better / worse by more than 10 %; the worst):

| ``h`` | capped | uncapped |
|---|---|---|
| the shift's | **0.737x** (51 / 6, 1.4x) | 0.711x (65 / 19, 6.7x) |
| the same tick's | 0.816x (42 / 10, 1.7x) | 0.789x (54 / 25, 2.8x) |

Capped for its fewer losses. On the check drives (seeds 0-19 of ``bench/virtual_sensor.py``, 200 simulated drives),
measured after that choice: 0.723x (97 drives better by more than 10 %, 8 worse, the worst 2.4x, a friction-drop
drive), the medians of ``default`` and ``highway`` no worse by more than 1 % (``v70/highway`` 0.062 m/s either way);
with the same-tick ``h`` capped 0.787x (79 / 23), uncapped 0.811x (104 / 62, 7x). Against the MLP baseline run
uncorrected, vx's virtual sensor went from 1.47x to 1.06x (the geometric mean; 96 of the 200 drives no worse instead
of 59), but the MLP gains as much from the same update (0.73x): with both corrected, as ``bench/virtual_sensor.py``
runs them, the LMN's vx virtual sensor stays 1.46x the MLP's. The update takes off either network's drift where the
car turns; it does not make the LMN's vx network drift less.

Fed back, the correction is a loop, but one that cannot run away: the gain is bounded (``K h < 1``, ``P`` capped),
and the corrected value is held inside the envelope and kinematic band again before it is fed back (flagged
implausible where that binds). The yaw rate's stays reported only (its fed-back form ran between its bounds, above).

Only while a virtual sensor's reader is measured: with both sensors out (``simulation``) there is nothing to
correct against. Nothing here does I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .regressors import same_tick_outputs

__all__ = ["OBSERVED_BY", "FED_BACK", "EPS", "Correction", "corrections", "corrected", "updated"]

OBSERVED_BY = {"yaw_rate": "ay", "vx": "ay"}
"""Per output whose virtual sensor is corrected: the measured output whose network serves as its measurement
model (it must read the corrected output's same-tick value)."""

FED_BACK = frozenset({"vx"})
"""The outputs whose corrected estimate is fed back, with a variance that grows while the sensor is out (the
module docstring, "vx: fed back"); the others are corrected with a fixed prior and reported only."""

EPS = 1e-4
"""Half-step of the central difference, in the corrected output's unit (rad/s, m/s)."""


class Correction(NamedTuple):
    """One corrected virtual sensor: its measurement model's output ``reader``, the prior variance ``P`` of its
    error and the reader's residual variance ``R``; for a fed-back one (``process_var > 0``) ``P`` is the cap of
    the variance, which grows by ``process_var`` a tick from 0 when the sensor drops out."""

    reader: str
    prior_var: float
    noise_var: float
    process_var: float = 0.0

    @property
    def fed_back(self) -> bool:
        return self.process_var > 0.0

    def predicted_var(self, var: float) -> float:
        """The error variance at this tick from the last tick's (0 on the first tick without the sensor): the fixed
        prior, or for a fed-back correction ``min(var + q, P)``."""
        if not self.fed_back:
            return self.prior_var
        return min(var + self.process_var, self.prior_var)


def corrections(specs: dict, virtual_var: dict, noise_var: dict) -> dict[str, Correction]:
    """The corrections that apply to networks ``specs`` (output -> RegressorSpec) with those variances: per
    output of :data:`OBSERVED_BY` whose reader is modelled, reads the output at the same tick, and whose
    variances are all positive and finite (for one of :data:`FED_BACK`, its own one-step residual variance too)."""
    out = {}
    for o, reader in OBSERVED_BY.items():
        if o not in specs or reader not in specs or o not in same_tick_outputs(specs[reader]):
            continue
        p, r = float(virtual_var.get(o, math.nan)), float(noise_var.get(reader, math.nan))
        q = float(noise_var.get(o, math.nan)) if o in FED_BACK else 0.0
        if math.isfinite(p) and math.isfinite(r) and math.isfinite(q) and p > 0.0 and r > 0.0 \
                and (q > 0.0 or o not in FED_BACK):
            out[o] = Correction(reader, p, r, q)
    return out


def updated(value: float, reader_plus: float, reader_minus: float, reader_measured: float, correction: Correction,
            var: float) -> tuple[float, float]:
    """``value`` after the update from the reader's measurement and its network's outputs at ``value +- EPS``
    (the module's equations), with ``var`` the variance of its error before the update
    (:meth:`Correction.predicted_var`); and the variance after it, ``(1 - K h) var``. ``(value, var)`` where any of
    them is not finite."""
    f0 = 0.5 * (reader_plus + reader_minus)
    h = (reader_plus - reader_minus) / (2.0 * EPS)
    gain = var * h / (h * h * var + correction.noise_var)
    out = value + gain * (reader_measured - f0)
    if not math.isfinite(out):
        return value, var
    return out, (1.0 - gain * h) * var


def corrected(value: float, reader_plus: float, reader_minus: float, reader_measured: float,
              correction: Correction) -> float:
    """``value`` after the update with the fixed prior ``P`` (:func:`updated`); ``value`` itself where any of
    them is not finite."""
    return updated(value, reader_plus, reader_minus, reader_measured, correction, correction.prior_var)[0]
