"""The free run's fast paths against its general step loop: the same estimates, saturation flags and linearisation
(what output-error training differentiates) to rounding, for a network scheduled by its own fed-back lag (vx), for
ones that are not (ay, the yaw rate), every output free at once, with bounds tight enough that the banded solve
has to hand over to the row-by-row recursion part way through, and on runs no longer than the lags."""

import numpy as np
import pytest

import online_lmn
from online_lmn import VehicleIdentifier
from online_lmn.freerun import free_run
from online_lmn.hbt import fit_hbt
from online_lmn.narx import narx_design
from online_lmn.noe import sensitivities
from online_lmn.regressors import RegressorSpec, Term, preset
from online_lmn.studies import split_train_test

OUTPUTS = ("vx", "ay", "yaw_rate")
START = 5


@pytest.fixture(scope="module")
def fitted():
    train, test = split_train_test(online_lmn.simulate(1200, seed=1, scenario="limit"))
    specs = preset("extended")
    # vx scheduled on its own fed-back lag alone (the preset's also has the slips and the turn, which the tree
    # prefers on this drive): the case the scheduled recursion exists for
    specs["vx"] = RegressorSpec("vx", specs["vx"].terms, (0,))
    ident = VehicleIdentifier(specs, training="one-step", max_leaves=4, criterion="max_leaves").fit(train)
    return ident, {c: test[c].to_numpy(float) for c in ("slip_fl", "slip_fr", "steer") + OUTPUTS}


def _tight(bounds, signals):
    """Bounds that cut the test part's extremes off: the estimates saturate on some rows, not on all."""
    out = dict(bounds)
    for o in OUTPUTS:
        lo, hi = np.quantile(signals[o], [0.1, 0.9])
        out[o] = (float(lo), float(hi))
    return out


def _assert_same_run(fast, slow, free):
    for o in free:
        np.testing.assert_array_equal(fast.saturated[o], slow.saturated[o])
        scale = np.nanmax(np.abs(slow.estimate[o]))
        np.testing.assert_allclose(fast.estimate[o], slow.estimate[o], rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("tight", [False, True], ids=["bounds", "tight-bounds"])
@pytest.mark.parametrize("free", [("vx",), ("ay",), ("yaw_rate",), OUTPUTS], ids=["vx", "ay", "yaw_rate", "all"])
def test_the_fast_paths_equal_the_step_loop(fitted, free, tight):
    ident, sig = fitted
    bounds = _tight(ident.bounds_, sig) if tight else ident.bounds_
    runs = [free_run(ident.networks_, ident.specs_, sig, free, START, bounds, vectorise=v) for v in (True, False)]
    _assert_same_run(*runs, free)
    if tight:
        for o in free:
            assert 0 < runs[1].saturated[o].sum() < 0.9 * len(sig[o])
    if len(free) == 1:  # the linearisation, alone and as output-error training reads it
        o = free[0]
        lin = [free_run({o: ident.networks_[o]}, {o: ident.specs_[o]}, sig, free, START, bounds, linearise=o,
                        vectorise=v).linearisation for v in (True, False)]
        for field in ("phi", "x", "feedback"):
            np.testing.assert_allclose(getattr(lin[0], field), getattr(lin[1], field), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(lin[0].saturated, lin[1].saturated)
        s = [sensitivities(x) for x in lin]
        np.testing.assert_allclose(s[0], s[1], rtol=1e-9, atol=1e-9 * np.abs(s[1]).max())


def test_vx_is_scheduled_by_its_own_fed_back_lag(fitted):
    """The case the scheduled recursion exists for is the one the fixture's vx network is (else the test above
    would not reach it), and ay's and the yaw rate's are the linear recursion's."""
    ident, _ = fitted
    for o, scheduled in (("vx", True), ("ay", False), ("yaw_rate", False)):
        spec, net = ident.specs_[o], ident.networks_[o]
        own = {j for j, t in enumerate(spec.terms) if t.signal == o and t.plain}
        assert bool(own & set(net.tree.feature.tolist())) is scheduled, o



@pytest.mark.parametrize("rows", [1, 2, 3, 4])
def test_a_run_no_longer_than_the_lags_equals_the_step_loop(fitted, rows):
    """A free run of one to four rows, as short as or shorter than the longest lag (the banded system is then
    narrower than its band): the presets' networks, and one that reads its own output three ticks back."""
    ident, sig = fitted
    short = {c: v[:START + rows] for c, v in sig.items()}
    for o in OUTPUTS:
        runs = [free_run(ident.networks_, ident.specs_, short, (o,), START, ident.bounds_, vectorise=v)
                for v in (True, False)]
        _assert_same_run(*runs, (o,))
    spec = RegressorSpec("ay", (Term("ay", 1), Term("ay", 3), Term("steer", 0), Term("vx", 1)), (3,))
    net, _ = fit_hbt(narx_design(sig, spec, 3), sig["ay"][3:], max_leaves=2, criterion="max_leaves",
                     split_features=spec.split_terms)
    runs = [free_run({"ay": net}, {"ay": spec}, short, ("ay",), START, None, vectorise=v) for v in (True, False)]
    _assert_same_run(*runs, ("ay",))
