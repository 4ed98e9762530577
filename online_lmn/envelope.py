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
recovers within the regressors' largest lag. Nothing here does I/O.
"""

from __future__ import annotations

import math

from .exceptions import ConfigurationError

__all__ = ["PLAUSIBLE_RANGE", "RANGE_MARGIN", "SYMMETRIC", "output_bounds", "check_ranges", "saturate"]

PLAUSIBLE_RANGE = {"vx": (0.0, 90.0), "ay": (-15.0, 15.0), "yaw_rate": (-2.5, 2.5)}
"""Physical range per output (m/s, m/s^2, rad/s)."""

SYMMETRIC = ("ay", "yaw_rate")
"""Outputs whose training range counts for both directions of turn: ``(-max |y|, max |y|)``."""

RANGE_MARGIN = 0.25
"""Default widening of the training range, as a share of its span, on each side."""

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
