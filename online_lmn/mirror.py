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
the one trained with the image stays unless its virtual sensor does worse on the measured hold-out by
:data:`IMAGE_MARGIN` or more. vx's network does not change sign
under the mirror and meets no new operating point in it (it is partitioned on vx and the slips; only the left
and right slips swap), so it trains on the drive alone.

It assumes what the mirror needs:

- a car symmetric left to right. A race car set up for an oval (stagger, cross weight, asymmetric camber) is not;
- a reflection about what the sensors read driving straight. Reflected about zero, an offset changes sign in the
  image, and the network learns the mean of the two, zero, instead of the offset. So a drive whose ay and yaw rate
  disagree (a mean of ``ay - vx * yaw_rate``, the mean rate of change of the lateral velocity, which vanishes over a
  drive, clearly away from zero) is mirrored about the readings of straight driving that :func:`sensor_zero`
  estimates, not about zero. A steering offset is not estimated: the steering angle is mirrored about zero.

Where they fail, the hold-out can say so (``"auto"``); ``mirror=True`` trusts them, ``mirror=False`` turns the
mirror off. (Mirroring always about zero, on the check drives of ``bench/virtual_sensor.py``: ay's and the yaw
rate's virtual sensors 3.8 % and 9.2 % lower, but the RAV4 log's 8-9 % higher, its rows of near-zero steering
reading ay 0.088 m/s² and yaw rate -0.006 rad/s; about the zero :func:`sensor_zero` finds there, -0.5 % and +1 %.
Chosen by the hold-out: 3.4 % and 6.7 % lower, the RAV4 unchanged. On development drives given the RAV4's
offsets, mirroring always about zero makes ay's virtual sensor 2.7 times as bad as not mirroring; chosen by the
hold-out, about the estimated zero, it is 7.7 % better than about zero and as good as on the same drives without
offsets, 0.0827 m/s² against 0.0833. See ``bench/virtual_sensor_history.md``.)
Nothing here does I/O.
"""

from __future__ import annotations

import numpy as np

from .envelope import partner_values

__all__ = ["NEGATED", "SWAPPED", "ODD_OUTPUTS", "IMAGE_MARGIN", "SENSOR_ZERO_SIGNALS", "keeps_image", "mirrored",
           "partners", "sensor_zero"]

NEGATED = ("steer", "ay", "yaw_rate")
"""Signals that change sign in the mirror image (ISO 8855: positive to the left, or counter-clockwise)."""

SWAPPED = (("slip_fl", "slip_fr"), ("slip_rl", "slip_rr"))
"""Left and right wheels, exchanged in the mirror image."""

ODD_OUTPUTS = ("ay", "yaw_rate")
"""The outputs whose networks train on the mirror image as well."""

SENSOR_ZERO_SIGNALS = ("vx", "ay", "yaw_rate", "steer") + tuple(w for pair in SWAPPED for w in pair)
"""The signals :func:`sensor_zero` reads (the first four needed, the wheels' slips where present): a caller holding a
table with other columns passes these alone (:class:`~online_lmn.singletrack.SingleTrack` does), so that a
non-numeric extra column cannot break it."""

IMAGE_MARGIN = 0.02
"""With ``mirror="auto"``, the network trained with the image stays unless its hold-out virtual-sensor error exceeds
the drive alone's by this share or more.

The symmetry is the car's physics; the hold-out, the training part's last fifth, is a few hundred rows of whatever
turns they hold, and a network that has never seen the other direction's hard turns does not show it there. When
the lower hold-out error alone decided, the ay network of ``v70/city/1006`` (a development drive) was fitted on the
drive alone, 0.5 % ahead on the hold-out: its training part turned left at up to 9.8 m/s² but right only to -4.6,
its test part turned right at -5.9, and the virtual sensor read -4.6 there (0.76 x the single-track model's error;
with the image, 0.35 x). Asymmetry the image cannot express (an oval racer's set-up, sensor offsets
:func:`sensor_zero` misses) shows as a larger gap. On the development seeds 1000-1019 of ``bench/virtual_sensor.py``
the margin lowered ay's and the yaw rate's virtual sensors 1.2 % (137 of 158 saturating drive-outputs within half
the single-track model's error, against 136); on the check drives nobody tuned on, 0.2 % (139 -> 140 of 162), the
real logs unchanged. See ``bench/virtual_sensor_history.md``."""


def keeps_image(drive_score: float, image_score: float, margin: float = IMAGE_MARGIN) -> bool:
    """Whether ``mirror="auto"`` keeps the network trained with the image: its hold-out virtual-sensor error
    ``image_score`` below ``(1 + margin)`` times the drive alone's ``drive_score``. Not where the image's is not a
    number (no hold-out, or a run that failed): nothing then says the image does no harm; but where only the drive
    alone's is not a number, the image is the one that ran."""
    if not np.isfinite(image_score):
        return False
    return not np.isfinite(drive_score) or image_score < drive_score * (1.0 + margin)


def partners(signals) -> set[str]:
    """The signals a mirror image of ``signals`` needs beyond them: the other wheel of each one swapped."""
    need = set()
    for left, right in SWAPPED:
        if left in signals or right in signals:
            need.update((left, right))
    return need - set(signals)


def mirrored(signals: dict, zero: dict | None = None) -> dict:
    """The mirror image of a drive given as signal name -> array (:data:`NEGATED` reflected about ``zero``'s
    reading of that signal, 0 where it has none: ``2 * zero - x``; :data:`SWAPPED` exchanged; everything else as it
    is). Raises ``KeyError`` naming a wheel whose partner is missing."""
    out = dict(signals)
    zero = zero or {}
    for name in NEGATED:
        if name in signals:
            z = float(zero.get(name, 0.0))
            out[name] = 2.0 * z - signals[name]
    for left, right in SWAPPED:
        if left in signals or right in signals:
            missing = [w for w in (left, right) if w not in signals]
            if missing:
                raise KeyError(f"the mirror image needs {missing[0]} to exchange it with its other wheel")
            out[left], out[right] = signals[right], signals[left]
    return out


def sensor_zero(signals: dict, threshold: float = 4.0, block: int = 100, linear_ay: float = 2.0) -> dict:
    """What ay and the yaw rate read when the car drives straight ahead, estimated from a drive (name -> array, with
    ``vx``, ``ay``, ``yaw_rate`` and ``steer``): ``{"ay": a0, "yaw_rate": r0}``, both 0 where the drive shows no
    offset.

    The lateral velocity's rate of change, ``ay - vx * yaw_rate`` of the true signals, averages out over a drive
    (its mean is the change of vy over the drive's duration). Measured with offsets it averages
    ``c = a0 - r0 * mean(vx)``. Where ``|c|`` is within ``threshold`` standard errors of zero (from the means of
    ``block``-row blocks, which the slow dynamics leave nearly independent) the sensors agree and the zero is
    taken as 0. Otherwise ``r0`` is the intercept of the linear tyres' steady yaw response: the yaw rate regressed
    on ``steer * vx^j`` (j = 1..3) and, for each axle in the drive, the left-right slip difference (the yaw moment of
    unequal traction) times ``vx^j`` (j = 0..2), over the rows with ``|ay| < linear_ay`` (m/s^2) and the yaw rate's
    rate of change below its median (near steady). Then ``a0 = c + r0 * mean(vx)``. With fewer than 20 such rows,
    ``r0 = 0`` and ``a0 = c``: the image then disagrees as the drive does. A steering offset would read as a yaw rate
    offset on the response; it is not told apart.

    (Over the 300 simulated drives of ``bench/virtual_sensor.py``, development and check, whose sensors have no
    offset, ``|c|`` stayed within 1.5 standard errors; the RAV4 log's is 42 of them away: ``c = 0.20`` m/s^2, its
    near-straight rows reading ay 0.09 m/s^2 and yaw rate -0.0066 rad/s. With offsets of 0.1 m/s^2 and 0.006 rad/s
    added to the 100 development drives (seeds 1000-1009), the estimates were within 0.022 m/s^2 and 0.0009 rad/s
    (0.103 and 0.0036 from the steering alone over all rows; 0.057 and 0.0031 with the slips), their errors along
    ``a0 = r0 * mean(vx)``, which ``c`` leaves open. On the 200 check drives, seeds 0-19, nobody tuned on: within
    0.024 and 0.0009 on 199, and on ``v70/limit/15`` the offsets were not found, its slides leaving ``c`` 3.5
    standard errors out, short of 4; the image is then reflected about zero and the hold-out judges it.)
    """
    none = {"ay": 0.0, "yaw_rate": 0.0}
    needed = SENSOR_ZERO_SIGNALS[:4]
    if any(k not in signals for k in needed):
        return none
    vx, ay, r, steer = (np.asarray(signals[k], dtype=float) for k in needed)
    e = ay - partner_values({"vx": vx, "yaw_rate": r}, "ay")  # ay's kinematic partner, vx * yaw_rate, as the band's
    ok = np.isfinite(e) & np.isfinite(steer)
    vx, ay, r, steer, e = vx[ok], ay[ok], r[ok], steer[ok], e[ok]
    nb = len(e) // block
    if nb < 4:  # too short to tell an offset from the dynamics
        return none
    means = e[:nb * block].reshape(nb, block).mean(axis=1)
    c, se = float(e.mean()), float(means.std(ddof=1) / np.sqrt(nb))
    if abs(c) <= threshold * se:
        return none
    rate = np.abs(np.gradient(r))
    lin = (np.abs(ay) < linear_ay) & (rate < np.median(rate))
    if lin.sum() < 20:  # no linear, steady range to find the yaw rate's zero on
        return {"ay": c, "yaw_rate": 0.0}
    cols = [np.ones(lin.sum())] + [steer[lin] * vx[lin] ** j for j in (1, 2, 3)]
    for left, right in SWAPPED:
        if left in signals and right in signals:
            diff = (np.asarray(signals[left], dtype=float) - np.asarray(signals[right], dtype=float))[ok][lin]
            if np.all(np.isfinite(diff)):  # an axle with a gap in its slips is left out, not fitted as NaN
                cols += [diff * vx[lin] ** j for j in (0, 1, 2)]
    r0 = float(np.linalg.lstsq(np.column_stack(cols), r[lin], rcond=None)[0][0])
    return {"ay": c + r0 * float(vx.mean()), "yaw_rate": r0}
