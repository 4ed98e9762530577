"""The yaw rate's virtual sensor corrected by the ay network's residual: a fixed-gain measurement update.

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

**The correction is reported, never fed back.** The virtual sensor's state (the past estimates its network and the
measurement model read) stays the uncorrected run, so the published value is a stable run plus a bounded,
non-recursive correction, and cannot diverge. Fed back, the update turns into an inverse of the ay network in the
yaw rate, whose zeros become the loop's poles: on the development drives it was better (-4.1 % in the geometric
mean, 89 of 100 within half the single-track model), but on the simulator's ``limit`` drive of seed 1 with the
previous release's yaw-rate regressors it tripled the error (0.031 -> 0.100 rad/s; 0.027 -> 0.082 on the training
drive itself), and on one check drive of ``bench/virtual_sensor.py`` it ran between its bounds (0.021 -> 0.64).

Its limit: the measurement model reads the uncorrected history's past yaw rates, which carry the same error, and
the update puts all of ay's residual on the current one. A yaw-rate network whose leaves are all off by 0.005 rad/s
(the simulator's ``default`` drive of seed 3; its lags build that up to an RMSE of 0.0125 rad/s) is corrected to
0.0080; one off by 0.02 (RMSE 0.050) is made worse (0.067). A model that far off is not what the fit produces,
but the update is a correction of small errors, not a rescue of a wrong model.

Why the yaw rate only. The converse, ay's virtual sensor corrected by the yaw-rate network's residual, has a weak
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

Only while a virtual sensor's reader is measured: with both sensors out (``simulation``) there is nothing to
correct against. Nothing here does I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .regressors import same_tick_outputs

__all__ = ["OBSERVED_BY", "EPS", "Correction", "corrections", "corrected"]

OBSERVED_BY = {"yaw_rate": "ay"}
"""Per output whose virtual sensor is corrected: the measured output whose network serves as its measurement
model (it must read the corrected output's same-tick value)."""

EPS = 1e-4
"""Half-step of the central difference, in the corrected output's unit (rad/s)."""


class Correction(NamedTuple):
    """One corrected virtual sensor: its measurement model's output ``reader``, the prior variance ``P`` of its
    error and the reader's residual variance ``R``."""

    reader: str
    prior_var: float
    noise_var: float


def corrections(specs: dict, virtual_var: dict, noise_var: dict) -> dict[str, Correction]:
    """The corrections that apply to networks ``specs`` (output -> RegressorSpec) with those variances: per
    output of :data:`OBSERVED_BY` whose reader is modelled, reads the output at the same tick, and whose
    variances are both positive and finite."""
    out = {}
    for o, reader in OBSERVED_BY.items():
        if o not in specs or reader not in specs or o not in same_tick_outputs(specs[reader]):
            continue
        p, r = float(virtual_var.get(o, math.nan)), float(noise_var.get(reader, math.nan))
        if math.isfinite(p) and math.isfinite(r) and p > 0.0 and r > 0.0:
            out[o] = Correction(reader, p, r)
    return out


def corrected(value: float, reader_plus: float, reader_minus: float, reader_measured: float,
              correction: Correction) -> float:
    """``value`` after the update from the reader's measurement and its network's outputs at ``value +- EPS``
    (the module's equations); ``value`` itself where any of them is not finite."""
    f0 = 0.5 * (reader_plus + reader_minus)
    h = (reader_plus - reader_minus) / (2.0 * EPS)
    p = correction.prior_var
    gain = p * h / (h * h * p + correction.noise_var)
    out = value + gain * (reader_measured - f0)
    return out if math.isfinite(out) else value
