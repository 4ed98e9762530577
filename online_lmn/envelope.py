"""Where an estimate may lie: the plausibility envelope of each output.

An estimate is *plausible* when it lies inside both

- the physical range of the output (:data:`PLAUSIBLE_RANGE`, configurable): no passenger car on a road has
  ``|ay| > 15 m/s^2`` or ``|yaw_rate| > 2.5 rad/s``, nor drives faster than 90 m/s;
- the output's training range widened by ``range_margin`` of its span on each side: further out the network is
  extrapolating from data it never saw, and its local models say nothing there. For ``ay`` and ``yaw_rate``
  (:data:`SYMMETRIC`) the training range is first mirrored about zero: their sign is only the direction of the
  turn (ISO 8855, positive to the left), and a car that turned left at 4.7 m/s^2 can turn right at 4.7 too. (Taken
  as it came, a training drive with gentler right turns than left ones clipped the virtual sensors in the first
  hard right turn: on both cars' development ``default`` drive of seed 1004, 3.2-4.6 sigma; mirrored, 1.3-1.8.)

What is done with an implausible estimate (the same offline and online, so that both agree):

- it is **saturated** to the envelope, flagged (``Flags.IMPLAUSIBLE``) and never marked valid: not held, because a
  held value would freeze a virtual sensor where it went wrong, while a saturated one keeps following the inputs
  and comes back into range by itself when they allow;
- it is fed back saturated, so a free run (a virtual sensor) cannot run away: its state stays inside the envelope;
- on the bus its validity bit is cleared (``*_EST_VALID = 0``).

When the measurement returns, the measured value replaces the estimate in the history at once, so the estimate
recovers within the regressors' largest lag.

The kinematic band
------------------
ay and the yaw rate are tied by ``ay = dvy/dt + vx r`` (planar motion, ISO 8855). While one of them is a virtual
sensor (its own sensor out) and the other and vx are measured, the measured pair says where the estimate may lie:
the yaw rate within ``w`` of ``ay / vx``, ay within ``w`` of ``vx r``, where ``w`` is the largest ``|dvy/dt| / vx``
(or ``|dvy/dt|``) of the training rows, widened like the envelope (``1 + 2 range_margin`` times: 1.5 by default,
as the mirrored training range). An estimate outside the band contradicts the sensors that are still working: it
is treated as implausible (saturated to the band, fed back so, flagged, not valid), the same as one outside the
envelope.

Where the measured partner lies *beyond* the envelope (the car turns harder than on any training row), the working
sensors say that the output is out there too, and the training range no longer says where it may lie: the
envelope is stretched toward the partner, up to the partner less :data:`BAND_SHORTFALL` (a quarter) of the band's
width, never past the physical range, and then narrowed to the band. An estimate there is plausible and valid (its
regressors beyond the training range still set ``Flags.EXTRAPOLATION``). It stops short of the partner because in a
spin the partner itself is off by up to the band's width (``ay/vx`` said 1.55 rad/s where the car yawed at 0.95 on
a development ``limit`` drive). Where band and envelope do not meet (a partner beyond the physical range), the
envelope alone counts. (On the development drives: held to the training range, ay's virtual sensor was 6.4 sigma
on the ``default`` drive of seed 1024 of the front-wheel-drive car, whose test part turns at 6.4 m/s^2 after a
training part within 2.7; with the stretch 2.6 sigma. Over 80 ``default`` drives, seeds 1010-1049 of both cars, ay
2.2 % lower in the geometric mean, none worse by 10 %, the worst 6.4 sigma -> 2.6; on seeds 1000-1019 of ``limit``
and ``drift``, the yaw rate 1 % higher on ``limit``, from one drive, 0.038 -> 0.057 rad/s, and no bound exceeded;
``city``, ``highway`` and ``default`` of seeds 1000-1009 unchanged. Stretching to the partner itself (a shortfall
of 0) doubled that ``limit`` drive's error and took it past the bench's bound; a shortfall of 0.5 or 1 left a
``default`` drive above 3 sigma. On the check drives nobody tuned on, the same models scored with and without the
stretch: ay's virtual sensor 6 % lower on ``highway`` drives, 0.7 % over all simulated drive-outputs, none worse
by 10 %; see ``bench/virtual_sensor_history.md``.)

A one-step estimate (its own sensor working) has no band: there the measurement itself may leave the training
drive's transients, and a band would only clip the estimate that follows it. Nor have the fit's own free runs
(hold-out scores, output-error training): the band is made of the same training rows, which lie inside it.

It catches the yaw rate's virtual sensor in a spin, where the local models extrapolate: on a development
``limit`` drive of the front-wheel-drive car (seed 1006) the car turns right at 9 m/s^2 while the driver
counter-steers left, and the virtual sensor said +0.6 rad/s; with the band its RMSE is 0.065 rad/s instead of
0.111. Over the development drives, seeds 1000-1009 of both cars and every scenario, the yaw rate's virtual sensor
is 7.5 % lower in the geometric mean on ``limit`` drives and within 1.3 % elsewhere (either way), ay's within 1 %:
its band is as wide as the drives' lateral-velocity transients (8.4 m/s^2 on a ``limit`` drive) and rarely binds.
(On the check drives, see ``bench/virtual_sensor_history.md``: the spins cut to a third, and a cost on some
``default`` drives, whose mild training part makes the band narrow.) Nothing here does I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .exceptions import ConfigurationError
from .narx import narx_design
from .regressors import RegressorSpec, Term

__all__ = ["PLAUSIBLE_RANGE", "RANGE_MARGIN", "EXTRAPOLATION_MARGIN", "SYMMETRIC", "KINEMATIC_PARTNER",
           "outside_range", "output_bounds", "check_ranges", "saturate", "partner_signals", "partner_values",
           "kinematic_widths", "KinematicBand", "BAND_SHORTFALL", "kinematic_bands", "banded"]

PLAUSIBLE_RANGE = {"vx": (0.0, 90.0), "ay": (-15.0, 15.0), "yaw_rate": (-2.5, 2.5)}
"""Physical range per output (m/s, m/s^2, rad/s)."""

SYMMETRIC = ("ay", "yaw_rate")
"""Outputs whose training range counts for both directions of turn: ``(-max |y|, max |y|)``."""

RANGE_MARGIN = 0.25
"""Default widening of the training range, as a share of its span, on each side."""

EXTRAPOLATION_MARGIN = 0.1
"""A regressor further outside its training range than this share of the range's span is extrapolated
(``Flags.EXTRAPOLATION`` online, :meth:`~online_lmn.identifier.NARXPredictions.outside_training_range` offline): the
local models say nothing out there."""


def outside_range(z: np.ndarray, margin: float = EXTRAPOLATION_MARGIN) -> np.ndarray:
    """Which scaled regressors ``z`` (the training range is [0, 1]) lie further outside it than ``margin``: the rule
    of ``Flags.EXTRAPOLATION`` (a NaN is neither inside nor outside; the compiled tick's
    :func:`online_lmn.kernels.regressors` has the same comparisons)."""
    return (z < -margin) | (z > 1.0 + margin)

KINEMATIC_PARTNER = {"yaw_rate": Term("ay", 0, (("vx", 0, -1),)), "ay": Term("vx", 0, (("yaw_rate", 0, 1),))}
"""Per output, its kinematic partner as a regressor term of the same tick, computed as the regressors are
(:func:`online_lmn.narx.term_value`, :func:`~online_lmn.narx.narx_design`: the divisor vx floored at
:data:`~online_lmn.regressors.V_MIN`): ``ay(k)/vx(k)`` for the yaw rate, ``vx(k)*yaw_rate(k)`` for ay
(``ay = dvy/dt + vx r``)."""

BAND_SHORTFALL = 0.25
"""Where a virtual sensor's measured partner lies beyond the envelope, the envelope is stretched toward it, up to
the partner less this share of the band's width (chosen on the development drives from 0, 0.25, 0.5 and 1; see
the module's text)."""


class KinematicBand(NamedTuple):
    """A virtual sensor's kinematic band as it is applied: its half-width, and the output's physical range, which
    bounds the envelope's stretch toward the partner."""

    width: float
    low: float
    high: float


_MIN_SPAN = 0.01  # share of the physical range below which a training span counts as that (a constant signal)


def saturate(v: float, lo: float, hi: float) -> tuple[float, bool]:
    """An estimate held inside its envelope ``[lo, hi]``, and whether it had to be (it was implausible). A NaN
    (only from non-finite parameters, which the learners never keep) becomes the bound nearest zero, flagged."""
    if v < lo:
        return lo, True
    if v > hi:
        return hi, True
    if v != v:
        return min(max(0.0, lo), hi), True
    return v, False


def check_ranges(plausible) -> dict[str, tuple[float, float]]:
    """The physical ranges: defaults, updated by a mapping ``output -> (low, high)``; errors name the output."""
    out = dict(PLAUSIBLE_RANGE)
    if plausible is None:
        return out
    if not isinstance(plausible, dict):
        raise ConfigurationError(f"plausible_range must map outputs to (low, high), got {plausible!r}")
    for name, rng in plausible.items():
        if name not in out:
            raise ConfigurationError(f"plausible_range: unknown output {name!r}; outputs are {list(out)}")
        try:
            lo, hi = (float(v) for v in rng)
        except (TypeError, ValueError) as err:
            raise ConfigurationError(f"plausible_range[{name!r}] must be (low, high), got {rng!r}") from err
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigurationError(f"plausible_range[{name!r}] = {rng!r} is not a finite, non-empty range")
        out[name] = (lo, hi)
    return out


def output_bounds(training_range: dict | None, plausible=None, margin: float = RANGE_MARGIN) -> dict:
    """The envelope ``output -> (low, high)``: the physical range intersected with the widened training range.

    Parameters
    ----------
    training_range : mapping output -> (min, max), optional
        The outputs' range over the training rows (none: the physical range alone); mirrored about zero for the
        outputs of :data:`SYMMETRIC`.
    plausible : mapping output -> (low, high), optional
        Overrides of :data:`PLAUSIBLE_RANGE`.
    margin : float
        Widening of the training range, share of its span per side.
    """
    if not margin >= 0:
        raise ConfigurationError(f"range_margin must be >= 0, got {margin}")
    phys = check_ranges(plausible)
    out = {}
    for name, (plo, phi) in phys.items():
        lo, hi = plo, phi
        if training_range and name in training_range:
            tlo, thi = training_range[name]
            if name in SYMMETRIC:
                thi = max(abs(tlo), abs(thi))
                tlo = -thi
            span = max(thi - tlo, _MIN_SPAN * (phi - plo))
            lo, hi = max(plo, tlo - margin * span), min(phi, thi + margin * span)
            if not lo < hi:  # the training data lie outside the physical range: trust the physics
                lo, hi = plo, phi
        out[name] = (float(lo), float(hi))
    return out


def partner_signals(output: str) -> tuple[str, ...]:
    """The signals of the kinematic partner of ``output`` (none for an output that has no partner)."""
    term = KINEMATIC_PARTNER.get(output)
    return tuple(sig for sig, _, _ in term.parts) if term is not None else ()


def partner_values(signals, output: str, start: int = 0) -> np.ndarray:
    """The kinematic partner of ``output`` on rows ``start ..`` of ``signals`` (mapping signal -> ndarray)."""
    return narx_design(signals, RegressorSpec(output, (KINEMATIC_PARTNER[output],)), start)[:, 0]


def kinematic_widths(drives, outputs, margin: float = RANGE_MARGIN) -> dict[str, float]:
    """The band's half-width per output with a partner: ``(1 + 2 margin)`` times the largest ``|y - partner|``
    over the rows of ``drives`` (mappings signal -> ndarray); outputs whose partner's signals are not all there
    get none."""
    out = {}
    for o in outputs:
        need = {o, *partner_signals(o)}
        if o not in KINEMATIC_PARTNER or not all(need <= set(d) for d in drives):
            continue
        dev = max(float(np.max(np.abs(d[o] - partner_values(d, o)))) for d in drives)
        if math.isfinite(dev):
            out[o] = (1.0 + 2.0 * margin) * dev
    return out


def kinematic_bands(widths: dict | None, plausible=None) -> dict[str, KinematicBand]:
    """The bands as the estimators apply them: per output with a width (:func:`kinematic_widths`), that width
    and the output's physical range (:func:`check_ranges` of ``plausible``)."""
    phys = check_ranges(plausible)
    return {o: KinematicBand(float(w), *phys[o]) for o, w in (widths or {}).items() if o in phys}


def banded(lo: float, hi: float, partner: float, band: KinematicBand) -> tuple[float, float]:
    """The envelope ``[lo, hi]`` stretched toward a partner beyond it (to ``partner -+ BAND_SHORTFALL * width``,
    inside the band's physical range) and narrowed to the band ``partner +- width``; the envelope alone where the
    two do not meet (or the partner is not finite)."""
    if not math.isfinite(partner):
        return lo, hi
    width = band.width
    reach = BAND_SHORTFALL * width
    slo, shi = max(band.low, min(lo, partner + reach)), min(band.high, max(hi, partner - reach))
    blo, bhi = max(slo, partner - width), min(shi, partner + width)
    return (blo, bhi) if blo <= bhi else (lo, hi)
