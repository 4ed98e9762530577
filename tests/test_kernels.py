"""The compiled tick (online_lmn.kernels, numba) against the numpy implementation it replaces: the same estimates,
flags, counters and learned state, on ordinary drives and on the rare paths (projection, a non-finite update,
missing outputs, held inputs)."""

import math

import numpy as np
import pytest

from online_lmn import Flags, OnlineIdentifier, VehicleIdentifier, kernels
from online_lmn.stability import is_stable, spectral_radius, unstable_rows

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba is not installed (the [fast] extra)")


def _pair(monkeypatch, ident, **kw):
    """The same learner twice: compiled, then numpy (ONLINE_LMN_COMPILED=0 at construction)."""
    monkeypatch.delenv("ONLINE_LMN_COMPILED", raising=False)
    fast = OnlineIdentifier(ident, **kw)
    monkeypatch.setenv("ONLINE_LMN_COMPILED", "0")
    slow = OnlineIdentifier(ident, **kw)
    monkeypatch.delenv("ONLINE_LMN_COMPILED")
    assert fast.stack_.compiled and fast.leaves_.compiled and fast.excitation_._compiled
    assert not (slow.stack_.compiled or slow.leaves_.compiled or slow.excitation_._compiled)
    return fast, slow


def _run_both(fast, slow, rows, extrapolating=None):
    """The largest relative difference of the estimates; ``extrapolating``: a dict counting, per output, the ticks
    flagged as extrapolating."""
    worst = 0.0
    for row in rows:
        a, b = fast.step(row), slow.step(row)
        for o in a:
            assert (a[o].mode, a[o].flags) == (b[o].mode, b[o].flags), (o, a[o], b[o])
            if extrapolating is not None and a[o].flags & Flags.EXTRAPOLATION:
                extrapolating[o] = extrapolating.get(o, 0) + 1
            if math.isfinite(b[o].value):
                worst = max(worst, abs(a[o].value - b[o].value) / (1.0 + abs(b[o].value)))
            else:
                assert not math.isfinite(a[o].value)
    return worst


def _same_state(fast, slow, rtol=1e-8):
    lf, ls = fast.leaves_, slow.leaves_
    assert fast.counters_ == slow.counters_
    assert np.array_equal(lf.n_updates_, ls.n_updates_)
    scale = np.abs(ls.theta_).max(axis=1, keepdims=True) + 1e-12
    assert np.abs(lf.theta_ - ls.theta_).max() <= rtol * scale.max()
    assert np.allclose(lf.P_, ls.P_, rtol=rtol, atol=rtol * np.abs(ls.P_).max())
    assert np.allclose(lf.lambda_, ls.lambda_, rtol=1e-12)
    assert np.allclose(fast.excitation_.var_, slow.excitation_.var_, rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("preset,error", [("extended", "local"), ("paper", "local"), ("extended", "global")])
def test_compiled_tick_equals_numpy(monkeypatch, train_test, fitted_extended, fitted_paper, preset, error):
    """A learning run over the default test drive, with gaps: a missing output (virtual sensor), a NaN input
    (held), and the excitation gate."""
    _, test = train_test
    ident = fitted_extended if preset == "extended" else fitted_paper
    fast, slow = _pair(monkeypatch, ident, error=error)
    rows = test.to_dict("records")
    for i in range(200, 230):
        rows[i] = dict(rows[i], yaw_rate=math.nan)
    for i in range(300, 304):
        rows[i] = dict(rows[i], steer=math.nan)
    extrapolating = {}
    worst = _run_both(fast, slow, rows, extrapolating)
    assert worst < 1e-9
    assert len(extrapolating) == 3, extrapolating  # (each network outside its range on ticks of its own)
    assert fast.counters_["leaf_updates"] > 1000 and fast.counters_["virtual"] >= 30 and fast.counters_["held"] > 0
    _same_state(fast, slow)



def test_compiled_network_outputs_equal_numpy(monkeypatch, fitted_extended, rng):
    """One network's output at a few rows (the virtual-sensor correction's two evaluations), compiled against the
    numpy tree of that network alone, at rows inside the training range and beyond it."""
    fast, slow = _pair(monkeypatch, fitted_extended)
    theta = fast.leaves_.theta_
    z_rows = rng.uniform(-0.5, 1.5, size=(5, fast.stack_.offset.size))
    for k in range(fast.stack_.n_nets):
        got, want = fast.stack_.outputs_of(k, z_rows, theta), slow.stack_.outputs_of(k, z_rows, theta)
        assert got.shape == (5,)
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
        one = fast.stack_.forward(z_rows[0], theta)[3][k]  # the full forward pass at the first row
        assert got[0] == pytest.approx(one, rel=1e-12, abs=1e-12)

def test_compiled_projection_equals_numpy(monkeypatch, train_test):
    """The adversarial drive of test_virtual_sensor (ay growing 8 % a tick) projects leaves on most ticks: the
    compiled projection gives the numpy one's parameters, and both stay inside the disc."""
    train, test = train_test
    ident = VehicleIdentifier("extended", training="one-step").fit(train)
    fast, slow = _pair(monkeypatch, ident, forgetting=0.95, min_excitation=0.0)
    rows = test.to_dict("records")
    ay, projected = 0.5, 0
    for i in range(400):
        row = dict(rows[i % len(rows)])
        ay = ay * 1.08 if abs(ay) < 12 else 0.5
        row["ay"] = ay
        a, b = fast.step(row), slow.step(row)
        assert a["ay"].flags == b["ay"].flags
        if i >= fast.max_lag:
            assert abs(a["ay"].value - b["ay"].value) <= 1e-7 * (1.0 + abs(b["ay"].value))
        projected += bool(a["ay"].flags & Flags.PROJECTED)
    assert projected > 50
    _same_state(fast, slow, rtol=1e-6)
    st = fast.stack_
    assert spectral_radius(st.ar_coefficients(fast.leaves_.theta_)).max() <= 0.999 + 1e-9


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_compiled_update_discards_a_non_finite_network(monkeypatch, fitted_extended, train_test):
    """An inf regressor makes one leaf's result non-finite: its whole network's update is discarded, as the numpy
    path does, and the other networks learn."""
    _, test = train_test
    fast, slow = _pair(monkeypatch, fitted_extended, min_excitation=0.0)
    rows = test.to_dict("records")
    _run_both(fast, slow, rows[:40])
    measured = [rows[40][o] for o in fast.outputs]
    tick = fast._estimate(rows[40], measured)
    x = tick.x.copy()
    k_ay = fast.outputs.index("ay")
    sl = fast.stack_.leaf_slices[k_ay]
    x[sl.start, 3] = 1e300  # x' P x overflows
    learn = [True] * len(fast.outputs)
    before = [(le.theta_.copy(), le.P_.copy()) for le in (fast.leaves_, slow.leaves_)]
    da = fast.leaves_.update(x, measured, tick.phi, learn, 0.0, 0.995, 100.0, tick.f)
    db = slow.leaves_.update(x, measured, tick.phi, learn, 0.0, 0.995, 100.0, tick.f)
    assert da.rejected == db.rejected and da.rejected[k_ay] and sum(da.rejected) == 1
    assert (da.n_rejected, da.n_updated) == (db.n_rejected, db.n_updated)
    for le, (theta0, p0) in zip((fast.leaves_, slow.leaves_), before):
        assert np.array_equal(le.theta_[sl], theta0[sl]) and np.array_equal(le.P_[sl], p0[sl])
        assert not np.array_equal(le.theta_, theta0)  # the other networks learned
        assert np.isfinite(le.theta_).all() and np.isfinite(le.P_).all()
    assert np.allclose(fast.leaves_.theta_, slow.leaves_.theta_, rtol=1e-10, atol=1e-12)


def test_a_failing_numba_falls_back_to_numpy(monkeypatch, caplog, fitted_extended, train_test):
    """numba installed but unable to compile (here: made to raise): one warning, and the learner runs on numpy with
    the same estimates as one built with the kernels switched off."""
    def broken():
        raise ImportError("numpy.core.multiarray failed to import")
    monkeypatch.setattr(kernels, "_COMPILED", None)
    monkeypatch.setattr(kernels, "_FAILED", None)
    monkeypatch.setattr(kernels, "_compile", broken)
    with caplog.at_level("WARNING", logger="online_lmn.kernels"):
        online = OnlineIdentifier(fitted_extended)
        OnlineIdentifier(fitted_extended)
    assert [r.getMessage() for r in caplog.records].count(
        "numba could not compile the online tick's kernels (ImportError: numpy.core.multiarray failed to import); "
        "the numpy code runs") == 1
    assert not (kernels.enabled() or online.stack_.compiled or online.leaves_.compiled or online.excitation_._compiled)
    with pytest.raises(RuntimeError, match="not available: ImportError"):
        kernels.compiled()
    monkeypatch.setenv("ONLINE_LMN_COMPILED", "0")
    ref = OnlineIdentifier(fitted_extended)
    for row in train_test[1].to_dict("records")[:100]:
        a, b = online.step(row), ref.step(row)
        assert all(a[o].value == b[o].value or not math.isfinite(b[o].value) for o in a)


def test_unstable_rows_equals_is_stable(rng):
    """The per-row test of the online update against the vectorised one, at and around the boundary."""
    for order in (1, 2, 3):
        a = rng.uniform(-2.0, 2.0, (400, order))
        rho = rng.uniform(0.9, 1.0, 400)
        rho[:5] = 0.98
        a[:5] = 0.0
        a[:5, 0] = [0.98, -0.98, 0.98 + 1e-9, 0.5, -0.98 - 1e-9]  # on, and a hair outside, the rim
        rows = sorted(rng.choice(400, 200, replace=False).tolist()) + list(range(5))
        expect = [i for i in rows if not is_stable(a[i:i + 1], rho[i])[0]]
        assert unstable_rows(a, rho.tolist(), rows) == expect
        assert 0 < len(expect) < len(rows)
