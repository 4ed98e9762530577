"""Change detection for covariance resetting: telling a change of the car or road from driving harder.

RLS with forgetting 0.995 remembers about 20 s; after a step change of the car (the road turning wet, a load, new
tyres) its covariances have shrunk and it takes that long to follow. Resetting the covariance when a change is
detected (Goodwin and Sin, *Adaptive Filtering, Prediction and Control*, 1984, sec. 3.3, covariance resetting)
re-learns in a few seconds instead; resetting at every rise of the errors makes the estimates noisy.

The errors rise for two reasons: the car changed, or it is driven harder than in the training drives, into the
tyres' saturation, where the model extrapolates (and where learning fast from a slide teaches the leaves a
smaller gain that they keep when the driving is mild again). A changed road shows in mild driving too, a harder
drive does not; so each network's statistic, the exponentially weighted mean square of its one-step a-priori error
(memory ``memory`` ticks), takes a tick's error only if the lateral acceleration stayed below ``mild`` times the
training range's largest |ay| over the last ``window`` ticks. The network's alarm fires when the statistic exceeds
``threshold`` times its training residual variance (``noise_var_``) and holds, firing no more, until it has fallen
below ``release`` times it.

Measured on development drives and kept (``bench/virtual_sensor_history.md``): without the gate the resets cost
`limit` drives 4-7 % in ay's virtual sensor; with it nothing. O(1) state; nothing here does I/O.
"""

from __future__ import annotations

import math

__all__ = ["ChangeDetector"]


class ChangeDetector:
    """Per network: the alarm of a change seen in mild driving.

    Parameters
    ----------
    noise_var : sequence of float
        Each network's training residual variance: the statistic's reference and its start. A network whose
        variance is not positive and finite (a noise-free or degenerate fit) has no reference: it never fires.
    lateral_limit : float
        The training range's largest |ay| (m/s²). Not finite (a model without an ay network or its training
        range): no tick is mild, and nothing fires.
    threshold, release : float
        Fire above ``threshold`` x ``noise_var``; the alarm ends below ``release`` x ``noise_var``.
    memory : float
        Memory of the statistic, in mild ticks taken.
    window, mild : int, float
        A tick is mild if |ay| stayed below ``mild`` x ``lateral_limit`` over the last ``window`` ticks.

    Attributes
    ----------
    mean_square_ : list of float
        The statistic, per network.
    alarm_ : list of bool
        Whether each network's alarm holds.
    recent_ : list of float
        |ay| of the last ``window`` ticks (a ring, ``inf`` before the first ones: not mild).
    position_ : int
        Where the next tick's |ay| goes in ``recent_``.
    """

    def __init__(self, noise_var, lateral_limit: float, threshold: float = 4.0, release: float = 1.5,
                 memory: float = 10.0, window: int = 10, mild: float = 0.5):
        self.noise_var = [float(v) for v in noise_var]
        self._reference = [v if 0.0 < v < math.inf else math.inf for v in self.noise_var]  # (no reference: ratio 0)
        self.lateral_limit = float(lateral_limit)
        self.threshold, self.release, self.memory = float(threshold), float(release), float(memory)
        self.window, self.mild = int(window), float(mild)
        self._mild_below = self.mild * self.lateral_limit if math.isfinite(self.lateral_limit) else -math.inf
        self.reset()

    def reset(self) -> None:
        """Back to no evidence: the statistic at the training residual, no alarm, no recent tick."""
        self.mean_square_ = [v if math.isfinite(v) else 0.0 for v in self.noise_var]
        self.alarm_ = [False] * len(self.noise_var)
        self.recent_ = [math.inf] * self.window
        self.position_ = 0

    def new_drive(self) -> None:
        """A new drive: no recent tick (the first ``window`` ticks are not mild); the evidence is kept."""
        self.recent_ = [math.inf] * self.window
        self.position_ = 0

    def ratios(self) -> list[float]:
        """The statistic over the training residual, per network."""
        return [s / v for s, v in zip(self.mean_square_, self._reference)]

    def observe(self, errors: list, learned: list, lateral: float) -> list[bool]:
        """One tick: each network's one-step a-priori error (measured - estimate; NaN without a measurement),
        whether the network learns from the tick, and the tick's ay (measured, or its estimate). Returns per
        network whether its alarm fires at this tick (its leaves' covariances are then reset)."""
        a = abs(lateral)
        self.recent_[self.position_] = a if a == a else math.inf  # (NaN: not mild)
        self.position_ = (self.position_ + 1) % self.window
        if not max(self.recent_) < self._mild_below:
            return [False] * len(errors)
        w = 1.0 / self.memory
        fired = []
        for k, (e, learn) in enumerate(zip(errors, learned)):
            fire = False
            if learn and math.isfinite(e):
                s = self.mean_square_[k] = (1.0 - w) * self.mean_square_[k] + w * e * e
                ratio = s / self._reference[k]
                fire = ratio > self.threshold and not self.alarm_[k]
                self.alarm_[k] = (self.alarm_[k] or fire) and ratio >= self.release
            fired.append(fire)
        return fired
