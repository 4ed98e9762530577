"""The mirror image of a drive: the car's left-right symmetry as training data.

A car symmetric about its x-z plane, driven through the mirror image of a manoeuvre (every left turn a right one),
answers with the mirror image of its response. In ISO 8855 axes (y left, z up) the steering, ay and the yaw rate
change sign, the left and right wheels exchange their slips, and vx stays as it is. :func:`mirrored` builds that
drive from a measured one.

With ``VehicleIdentifier(mirror=...)`` the networks of the outputs that change sign (:data:`ODD_OUTPUTS`) may
train on each drive and on its mirror image. Every turn of the training drive then teaches the other direction
too, and where the car slid one way only, the network has seen a slide both ways: the virtual sensor meets fewer
regressors outside its training range. The physics stays exact: the mirror image is a drive the same car could
make. With ``mirror="auto"`` (the default, with free-run training) each of those networks is fitted both ways and
the one whose virtual sensor does better on the measured hold-out stays. vx's network does not change sign
under the mirror and meets no new operating point in it (it is partitioned on vx and the slips; only the left
and right slips swap), so it trains on the drive alone.

It assumes what the mirror needs:

- a car symmetric left to right. A race car set up for an oval (stagger, cross weight, asymmetric camber) is not;
- sensors zeroed to straight-ahead driving. An offset changes sign in the mirror image, and the network learns
  their mean, zero, instead of the offset.

Where they fail, the hold-out can say so (``"auto"``); ``mirror=True`` trusts them, ``mirror=False`` turns the
mirror off. (Mirroring always, on the check drives of ``bench/virtual_sensor.py``: ay's and the yaw rate's virtual
sensors 3.8 % and 9.2 % lower, but the RAV4 log's 8-9 % higher, its rows of near-zero steering reading ay 0.088 m/s²
and yaw rate -0.006 rad/s. Chosen by the hold-out: 3.4 % and 6.7 % lower, the RAV4 unchanged. See the README.)
Nothing here does I/O.
"""

from __future__ import annotations

__all__ = ["NEGATED", "SWAPPED", "ODD_OUTPUTS", "mirrored", "partners"]

NEGATED = ("steer", "ay", "yaw_rate")
"""Signals that change sign in the mirror image (ISO 8855: positive to the left, or counter-clockwise)."""

SWAPPED = (("slip_fl", "slip_fr"), ("slip_rl", "slip_rr"))
"""Left and right wheels, exchanged in the mirror image."""

ODD_OUTPUTS = ("ay", "yaw_rate")
"""The outputs whose networks train on the mirror image as well."""


def partners(signals) -> set[str]:
    """The signals a mirror image of ``signals`` needs beyond them: the other wheel of each one swapped."""
    need = set()
    for left, right in SWAPPED:
        if left in signals or right in signals:
            need.update((left, right))
    return need - set(signals)


def mirrored(signals: dict) -> dict:
    """The mirror image of a drive given as signal name -> array (:data:`NEGATED` negated, :data:`SWAPPED`
    exchanged, everything else as it is). Raises ``KeyError`` naming a wheel whose partner is missing."""
    out = dict(signals)
    for name in NEGATED:
        if name in signals:
            out[name] = -signals[name]
    for left, right in SWAPPED:
        if left in signals or right in signals:
            missing = [w for w in (left, right) if w not in signals]
            if missing:
                raise KeyError(f"the mirror image needs {missing[0]} to exchange it with its other wheel")
            out[left], out[right] = signals[right], signals[left]
    return out
