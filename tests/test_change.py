"""Covariance resetting on a detected change (online_lmn.change): what the detector takes, when it fires, what a
reset does to the leaves, and the learner across a friction drop."""

import json
import math

import numpy as np
import pytest

import online_lmn
from online_lmn import Flags, OnlineIdentifier
from online_lmn.change import ChangeDetector


def _detector():
    return ChangeDetector([1.0, 4.0], lateral_limit=8.0, threshold=4.0, release=1.5, memory=10, window=3, mild=0.5)


def test_errors_in_hard_driving_never_reach_the_statistic():
    det = _detector()
    for _ in range(50):  # errors 10 sigma, but |ay| at 5 m/s^2, above half the training range's 8
        assert det.observe([10.0, 20.0], [True, True], 5.0) == [False, False]
    assert det.mean_square_ == [1.0, 4.0] and det.alarm_ == [False, False]
    # one hard tick keeps the next window - 1 ticks out too: the last second must have been mild
    det.observe([0.0, 0.0], [True, True], -6.0)
    for _ in range(2):
        det.observe([10.0, 20.0], [True, True], 1.0)
    assert det.mean_square_ == [1.0, 4.0]
    # the first mild tick with a full mild window counts
    det.observe([10.0, 0.0], [True, True], 1.0)
    assert det.mean_square_ == pytest.approx([0.9 * 1.0 + 0.1 * 100.0, 0.9 * 4.0])


def test_the_alarm_fires_once_holds_and_releases():
    det = _detector()
    for _ in range(3):
        det.observe([0.0, 0.0], [True, True], 0.0)  # fill the window
    fired = [det.observe([3.0, 0.0], [True, True], 0.5)[0] for _ in range(40)]
    assert fired.count(True) == 1 and det.alarm_[0] and not det.alarm_[1]  # a lasting change: one reset
    # at the first tick the statistic passed 4 x the residual: 1.8, 2.52, 3.17, 3.75, then 4.28
    assert fired.index(True) == 4
    # a tick the network does not learn from (no measurement, not excited) changes nothing
    before = list(det.mean_square_)
    assert det.observe([math.nan, 50.0], [False, False], 0.5) == [False, False] and det.mean_square_ == before
    # the errors fall back: the alarm holds until the ratio is below 1.5, then may fire again
    while det.alarm_[0]:
        assert det.observe([0.0, 0.0], [True, True], 0.5) == [False, False]
    assert det.ratios()[0] < 1.5
    assert any(det.observe([3.0, 0.0], [True, True], 0.5)[0] for _ in range(40))


def test_without_a_lateral_range_nothing_fires():
    det = ChangeDetector([1.0], lateral_limit=math.nan)
    assert not any(det.observe([100.0], [True], 0.0)[0] for _ in range(50))
    assert det.mean_square_ == [1.0]
    det = ChangeDetector([1.0], lateral_limit=8.0)
    assert not any(det.observe([100.0], [True], math.nan)[0] for _ in range(50))  # an unknown ay is not mild
    det = ChangeDetector([0.0, math.nan, 1.0], lateral_limit=8.0, window=1)  # no reference for the first two
    assert [any(f) for f in zip(*(det.observe([100.0] * 3, [True] * 3, 0.0) for _ in range(5)))] == [False, False, True]
    assert det.ratios()[:2] == [0.0, 0.0]


@pytest.fixture(scope="module")
def friction_drop():
    """A drive whose road turns wet at row 750; the model fitted on its first 600 (dry) rows."""
    df = online_lmn.simulate(1500, seed=1, scenario="drift")
    ident = online_lmn.VehicleIdentifier("extended").fit(df.iloc[:600])
    return df, ident


def test_a_reset_scales_the_covariances_up_to_the_trace_bound(friction_drop):
    _, ident = friction_drop
    online = OnlineIdentifier(ident, trace_factor=5.0)
    leaves, stack = online.leaves_, online.stack_
    k = online.outputs.index("ay")
    before = leaves.P_.copy()
    leaves.P_[stack.leaf_slices[k].start] *= 4.0  # a leaf already near its bound (5 x its seed's trace)
    near = leaves.P_[stack.leaf_slices[k].start].copy()
    leaves.inflate([o == "ay" for o in online.outputs], 10.0, 5.0)
    trace = np.einsum("mii->m", leaves.P_)
    bound = leaves.trace_bound(5.0)
    sl = stack.leaf_slices[k]
    np.testing.assert_allclose(trace[sl], bound[sl], rtol=1e-12)  # 10 x would pass the bound: capped at it
    np.testing.assert_allclose(leaves.P_[sl.start], near * 1.25, rtol=1e-12)  # the near one by the rest, 1.25
    others = np.ones(stack.n_leaves, bool)
    others[sl] = False
    np.testing.assert_array_equal(leaves.P_[others], before[others])  # the other networks untouched
    online.leaves_.inflate([True] * len(online.outputs), 10.0, 5.0)  # at the bound: stays
    np.testing.assert_allclose(np.einsum("mii->m", leaves.P_)[sl], bound[sl], rtol=1e-12)


def test_the_learner_resets_after_the_friction_drop_and_follows_it_faster(friction_drop):
    df, ident = friction_drop
    rest = df.iloc[600:].reset_index(drop=True)
    drop = df.attrs["drop_index"] - 600
    learner = OnlineIdentifier(ident)
    run = learner.run(rest)
    plain = OnlineIdentifier(ident, reset_factor=1.0).run(rest)
    resets = {o: np.flatnonzero(run[f"{o}_flags"].to_numpy() & Flags.RESET) for o in learner.outputs}
    assert sum(len(r) for r in resets.values()) == learner.counters_["covariance_resets"] > 0
    assert all(r.size == 0 or r.min() > drop for r in resets.values()), (drop, resets)  # no alarm on the dry road
    assert resets["vx"].size and resets["vx"].min() < drop + 50  # within 5 s of the drop
    for o in learner.outputs:  # on the wet road, one step ahead, every output closer than without resetting
        y = rest[o].to_numpy()[drop:]
        assert online_lmn.rmse(y, run[o].to_numpy()[drop:]) < online_lmn.rmse(y, plain[o].to_numpy()[drop:]), o
    assert not (plain[[f"{o}_flags" for o in learner.outputs]].to_numpy() & Flags.RESET).any()


def test_a_state_saved_during_an_alarm_resumes_it_exactly(friction_drop, tmp_path):
    df, ident = friction_drop
    rows = df.iloc[600:].to_dict("records")
    whole = OnlineIdentifier(ident)
    ref = [whole.step(r) for r in rows]
    first = OnlineIdentifier(ident)
    got = [first.step(r) for r in rows[:170]]  # the road turned wet at 150, vx's alarm fired at 166
    assert any(first.change_.alarm_) and first.counters_["covariance_resets"] > 0
    change = first.diagnostics()["change"]
    assert change["vx"]["alarm"] and change["vx"]["ratio"] >= 1.5
    path = tmp_path / "state.json"
    first.save(path)
    resumed = OnlineIdentifier.load(path, ident)
    got += [resumed.step(r) for r in rows[170:]]
    assert got == ref
    assert resumed.counters_ == whole.counters_ and resumed.change_.mean_square_ == whole.change_.mean_square_
    # a state written before resetting existed (version 4) learned without it, and resumes so
    d = json.loads(path.read_text())
    saved = d["state"].pop("change")
    del d["params"]["reset_factor"], d["params"]["change_threshold"]
    path.write_text(json.dumps(dict(d, version=4)))
    old = OnlineIdentifier.load(path, ident)
    assert old.reset_factor == 1.0 and old.change_threshold == 4.0
    d["state"]["change"] = {"mean_square": [1.0], "alarm": [False], "recent": [], "position": 0}
    path.write_text(json.dumps(dict(d, version=5)))
    with pytest.raises(online_lmn.ModelFileError, match=r"corrupt online state.*'mean_square' has 1 values"):
        OnlineIdentifier.load(path, ident)
    d["state"]["change"] = dict(saved, alarm=[None, False, False])
    path.write_text(json.dumps(dict(d, version=5)))
    with pytest.raises(online_lmn.ModelFileError, match=r"corrupt online state.*'change' alarm must hold true/false"):
        OnlineIdentifier.load(path, ident)
    d["state"]["change"] = dict(saved, mean_square=[None, 1.0, 1.0])
    path.write_text(json.dumps(dict(d, version=5)))
    with pytest.raises(online_lmn.ModelFileError, match=r"non-finite values in \['change mean_square'\]"):
        OnlineIdentifier.load(path, ident)


def test_a_new_drive_keeps_the_evidence_and_waits_a_second(friction_drop):
    df, ident = friction_drop
    online = OnlineIdentifier(ident)
    online.run(df.iloc[600:770])  # into vx's alarm
    alarm, mean_square = list(online.change_.alarm_), list(online.change_.mean_square_)
    online.new_drive()
    assert online.change_.alarm_ == alarm and online.change_.mean_square_ == mean_square and any(alarm)
    assert online.change_.recent_ == [math.inf] * online.change_.window  # not mild until a second has been seen
    for row in df.iloc[770:770 + online.change_.window].to_dict("records"):
        online.step(row)  # the lag history's warm-up, then ticks whose errors do not count yet
    assert online.change_.mean_square_ == mean_square


def test_reset_settings_are_checked(friction_drop):
    _, ident = friction_drop
    with pytest.raises(online_lmn.ConfigurationError, match="reset_factor must be in"):
        OnlineIdentifier(ident, reset_factor=0.5)
    with pytest.raises(online_lmn.ConfigurationError, match="change_threshold must be in"):
        OnlineIdentifier(ident, change_threshold=1.5)
    online = OnlineIdentifier(ident).set_params(change_threshold=8.0)
    assert online.change_.threshold == 8.0


def test_the_change_alarm_is_on_the_bus_while_it_holds(friction_drop):
    """LMN_STATUS.CHANGE_ALARM (virtual bus, our DBC) is 1 exactly on the ticks after which the API's learner, run on
    the same quantised data, holds an alarm: never on the dry road, and on the wet one."""
    from online_lmn.canbus.database import LMNCodec
    from online_lmn.canbus.demo import bus_round_trip
    from online_lmn.canbus.encode import quantised_drive
    df, ident = friction_drop
    rest = df.iloc[600:].reset_index(drop=True)
    trip = bus_round_trip(ident, rest)
    assert trip["ticks_lost"] == 0 and len(trip["status"]) == len(rest)
    learner = OnlineIdentifier(ident)
    holds = []
    for row in quantised_drive(rest, LMNCodec()).to_dict("records"):
        learner.step(row)
        holds.append(int(any(learner.change_.alarm_)))
    assert [s["CHANGE_ALARM"] for s in trip["status"]] == holds
    drop = df.attrs["drop_index"] - 600
    assert not any(holds[:drop]) and sum(holds[drop:]) > 10
