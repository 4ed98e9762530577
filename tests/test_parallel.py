"""The parallel model the online learner trains for free run on (online_lmn.parallel): output error."""
import copy
import json
import math

import numpy as np
import pytest

import online_lmn
from online_lmn import OnlineIdentifier
from online_lmn.studies import online_virtual_sensor, prequential


def _parallel_run(online, rows):
    """The learner stepped over ``rows``; per row its parallel estimates after the row (NaN while warming up)."""
    out = np.full((len(rows), len(online.outputs)), np.nan)
    for i, r in enumerate(rows.to_dict("records")):
        online.step(r)
        if online.parallel_.started:
            out[i] = online.parallel_.estimates[:, 0]
    return out


@pytest.mark.parametrize("drive", ["default", "limit"])
def test_the_parallel_model_is_each_outputs_virtual_sensor(fitted_extended, train_test, drive):
    """Never excited (so nothing is learned), the parallel estimates are, output by output, the virtual sensor's
    estimates of the frozen model (its sensor out after the warm-up rows, the others measured), before the
    observer's published correction: the regressors output-error learning uses are the virtual sensor's own. On
    a ``limit`` drive, harder than the default data's, the envelope and the kinematic band hold the virtual sensor
    on many rows, and the parallel model alike."""
    if drive == "default":
        test = train_test[1].iloc[:400].reset_index(drop=True)
    else:
        test = online_lmn.simulate(500, seed=1, scenario="limit")
    online = OnlineIdentifier(fitted_extended, min_excitation=1e9, training="simulation")
    par = _parallel_run(online, test)
    assert online.counters_["updates"] == 0
    plain = copy.deepcopy(fitted_extended).set_params(observer=False)
    scores, vs = plain.score(test, "virtual-sensor", return_predictions=True)
    if drive == "limit":
        assert scores["ay"]["saturated"] > 10 and scores["yaw_rate"]["saturated"] > 50
    lag = fitted_extended.max_lag_
    for k, o in enumerate(online.outputs):
        np.testing.assert_allclose(par[lag:, k], vs[o].to_numpy()[lag:], rtol=1e-9, atol=1e-9, err_msg=o)
    assert np.isnan(par[:lag]).all()


def test_output_error_learning_keeps_what_the_free_run_training_bought():
    """On a drive where learning by equation error makes the yaw rate's virtual sensor worse than the frozen model
    (the rear-wheel-drive car's road turning wet; the online learner's worst case in ``bench/online_virtual_sensor.py``
    before it trained for free run), output-error learning keeps it at the frozen model's level: 0.0048 rad/s frozen,
    0.0130 by equation error, 0.0049 by output error, measured on this drive (a development seed)."""
    df = online_lmn.simulate(2500, seed=1047, scenario="drift", params="rwd")
    a, b = 1000, 1750
    ident = online_lmn.VehicleIdentifier("extended", drive="rwd").fit(df.iloc[:a])
    test = df.iloc[b:].reset_index(drop=True)
    lag = ident.max_lag_
    y = test["yaw_rate"].to_numpy()

    def rmse(est):
        return float(np.sqrt(np.mean((np.asarray(est)[lag:] - y[lag:]) ** 2)))

    frozen = rmse(ident.predict(test, "virtual-sensor")["yaw_rate"])
    scores = {}
    for training in ("one-step", "simulation"):
        online = OnlineIdentifier(ident, training=training)
        prequential(online, df.iloc[a:b])
        run, _ = online_virtual_sensor(lambda online=online: copy.deepcopy(online), test)
        scores[training] = rmse(run["yaw_rate"])
    assert scores["simulation"] <= 0.6 * scores["one-step"], scores
    assert scores["simulation"] <= 1.1 * frozen, (scores, frozen)


def test_training_is_a_hyperparameter(fitted_extended, train_test):
    default = OnlineIdentifier(fitted_extended)  # whatever the model's training
    assert default.training == "auto" and default.modes_ == ["one-step", "one-step", "both"]
    assert default.outputs == ["vx", "ay", "yaw_rate"]
    with pytest.raises(online_lmn.ConfigurationError, match="training"):
        OnlineIdentifier(fitted_extended, training="free-run")
    test = train_test[1].iloc[:200].reset_index(drop=True)
    a = OnlineIdentifier(fitted_extended, training="simulation").run(test)
    b = OnlineIdentifier(fitted_extended).run(test)
    assert not np.array_equal(a["yaw_rate"].to_numpy()[50:], b["yaw_rate"].to_numpy()[50:])  # they learn apart
    # switched mid-drive, the parallel model begins again from the history at the next tick
    online = OnlineIdentifier(fitted_extended, training="one-step")
    prequential(online, test.iloc[:50])
    assert not online.parallel_.learned and online.free_run_leaves_ is None  # no parallel model runs
    online.set_params(training="simulation")
    assert not online.parallel_.started
    prequential(online, test.iloc[50:60])
    assert online.parallel_.started
    online.new_drive()
    assert not online.parallel_.started


def test_training_per_output(fitted_extended, train_test):
    """``training={"yaw_rate": "simulation"}``: the yaw rate's network learns on its parallel model, the others as
    by equation error, bit for bit (with every sensor working their regressors are measurements either way)."""
    test = train_test[1].iloc[:300].reset_index(drop=True)
    mixed = OnlineIdentifier(fitted_extended, training={"yaw_rate": "simulation"})
    plain, free = OnlineIdentifier(fitted_extended), OnlineIdentifier(fitted_extended, training="simulation")
    for online in (mixed, plain, free):
        prequential(online, test)
    for o in ("vx", "ay"):
        assert np.array_equal(mixed.network_parameters(o), plain.network_parameters(o)), o
    assert np.array_equal(mixed.network_parameters("yaw_rate"), free.network_parameters("yaw_rate"))
    assert not np.array_equal(mixed.network_parameters("yaw_rate"), plain.network_parameters("yaw_rate"))
    assert mixed.parallel_.learned == {"yaw_rate"}
    for bad in ({"yaw": "simulation"}, {"yaw_rate": "free-run"}, 3):
        with pytest.raises(online_lmn.ConfigurationError, match="training"):
            OnlineIdentifier(fitted_extended, training=bad)


def _whole_and_resumed(ident, rows, path, training):
    """A learner stepped over all ``rows``, and one saved to ``path`` half-way and resumed from it; both asserted to
    give the same estimates on every row."""
    whole = OnlineIdentifier(ident, training=training)
    ref = [whole.step(r) for r in rows]
    first = OnlineIdentifier(ident, training=training)
    got = [first.step(r) for r in rows[:150]]
    first.save(path)
    resumed = OnlineIdentifier.load(path, ident)
    got += [resumed.step(r) for r in rows[150:]]
    assert got == ref
    return whole, resumed


def test_a_state_resumes_the_parallel_model_bit_for_bit(fitted_extended, train_test, tmp_path):
    rows = train_test[1].iloc[:300].to_dict("records")
    path = tmp_path / "state.json"
    whole, resumed = _whole_and_resumed(fitted_extended, rows, path, {"ay": "simulation", "yaw_rate": "simulation"})
    assert np.array_equal(resumed.parallel_.estimates, whole.parallel_.estimates, equal_nan=True)  # vx: none
    assert np.array_equal(resumed.leaves_.theta_, whole.leaves_.theta_)
    # a state written before the parallel model (version 2) learned by equation error, and resumes so
    d = json.loads(path.read_text())
    assert d["version"] == 6 and d["params"]["training"] == {"ay": "simulation", "yaw_rate": "simulation"}
    assert "free_run" not in d["state"]  # no network learned both ways
    assert resumed.parallel_.learned == {"ay", "yaw_rate"}
    del d["params"]["training"], d["state"]["parallel"]
    del d["params"]["reset_factor"], d["params"]["change_threshold"], d["state"]["change"]  # (version 5 on)
    path.write_text(json.dumps(dict(d, version=2)))
    old = OnlineIdentifier.load(path, fitted_extended)
    assert old.training == "one-step" and not old.parallel_.learned
    assert math.isfinite(old.step(rows[150])["ay"].value)


def test_both_keeps_one_set_learned_each_way(fitted_extended, train_test):
    """``training={"yaw_rate": "both"}``: the yaw rate's one-step set learns, and estimates one step ahead, exactly
    as the equation-error learner's; its free-run set learns, and runs the virtual sensor, exactly as the
    output-error learner's; the other networks as by equation error. No trade between the two estimates."""
    test = train_test[1].reset_index(drop=True)
    learn, after = test.iloc[:400], test.iloc[400:].reset_index(drop=True)
    learners = {name: OnlineIdentifier(fitted_extended, training=training) for name, training in
                (("one-step", "one-step"), ("simulation", {"yaw_rate": "simulation"}), ("both", {"yaw_rate": "both"}))}
    one_step = {name: prequential(online, learn) for name, online in learners.items()}
    both, ee, oe = learners["both"], learners["one-step"], learners["simulation"]
    assert both.counters_["updates"] > 1000 and both.counters_ == ee.counters_
    for o in both.outputs:
        assert np.array_equal(both.network_parameters(o), ee.network_parameters(o)), o
        np.testing.assert_array_equal(one_step["both"][o].to_numpy(), one_step["one-step"][o].to_numpy())
    assert np.array_equal(both.network_parameters("yaw_rate", free_run=True), oe.network_parameters("yaw_rate"))
    assert np.array_equal(both.covariances("yaw_rate", free_run=True), oe.covariances("yaw_rate"))
    assert not np.array_equal(both.network_parameters("yaw_rate", free_run=True), both.network_parameters("yaw_rate"))
    runs = {name: online_virtual_sensor(lambda online=online: copy.deepcopy(online), after)[0]
            for name, online in learners.items()}
    np.testing.assert_array_equal(runs["both"]["yaw_rate"], runs["simulation"]["yaw_rate"])
    assert not np.allclose(runs["both"]["yaw_rate"], runs["one-step"]["yaw_rate"], equal_nan=True)
    for o in ("vx", "ay"):  # their networks learn as by equation error while the yaw rate's sensor is out
        np.testing.assert_array_equal(runs["both"][o], runs["one-step"][o])
    # a tick with the yaw rate's sensor out estimates with the free-run set, the other networks as before
    row = after.iloc[10].to_dict()
    est = both.predict_one(dict(row, yaw_rate=float("nan")))
    assert est["yaw_rate"] != both.predict_one(row)["yaw_rate"]
    assert est["yaw_rate"] == oe.predict_one(dict(row, yaw_rate=float("nan")))["yaw_rate"]
    # the free-run set: in the diagnostics, and in the identifier the learner gives (by default)
    assert set(both.diagnostics()["free_run"]) == {"yaw_rate"}
    np.testing.assert_array_equal(both.to_identifier().networks_["yaw_rate"].theta,
                                  oe.to_identifier().networks_["yaw_rate"].theta)
    np.testing.assert_array_equal(both.to_identifier(free_run=False).networks_["yaw_rate"].theta,
                                  ee.to_identifier().networks_["yaw_rate"].theta)
    with pytest.raises(online_lmn.ConfigurationError, match="both ways"):
        both.network_parameters("ay", free_run=True)


def test_switching_to_and_from_both(fitted_extended, train_test):
    """A network that comes to learn both ways starts its free-run set from its parameters as they stand; leaving
    for ``"simulation"`` it keeps the free-run set, for ``"one-step"`` the one-step set."""
    test = train_test[1].iloc[:300].reset_index(drop=True)
    online = OnlineIdentifier(fitted_extended, training="one-step")
    prequential(online, test.iloc[:100])
    learned = online.network_parameters("yaw_rate")
    online.set_params(training={"yaw_rate": "both"})
    assert np.array_equal(online.network_parameters("yaw_rate", free_run=True), learned)
    prequential(online, test.iloc[100:200])
    free, one = online.network_parameters("yaw_rate", free_run=True), online.network_parameters("yaw_rate")
    online.set_params(forgetting=0.99)  # another parameter: both sets kept
    assert np.array_equal(online.network_parameters("yaw_rate", free_run=True), free)
    online.set_params(training={"yaw_rate": "simulation"})
    assert online.free_run_leaves_ is None and np.array_equal(online.network_parameters("yaw_rate"), free)
    online.set_params(training="both")
    prequential(online, test.iloc[200:])
    one = online.network_parameters("yaw_rate")
    online.set_params(training="one-step")
    assert online.free_run_leaves_ is None and np.array_equal(online.network_parameters("yaw_rate"), one)


def test_a_state_resumes_both_sets_bit_for_bit(fitted_extended, train_test, tmp_path):
    rows = train_test[1].iloc[:300].to_dict("records")
    for r in rows[200:240]:  # the yaw rate's sensor out a while: the virtual sensor runs on the free-run set
        r["yaw_rate"] = float("nan")
    path = tmp_path / "state.json"
    whole, resumed = _whole_and_resumed(fitted_extended, rows, path, "both")
    for o in whole.outputs:
        assert np.array_equal(resumed.network_parameters(o, free_run=True), whole.network_parameters(o, free_run=True))
        assert np.array_equal(resumed.covariances(o), whole.covariances(o))
    d = json.loads(path.read_text())
    assert set(d["state"]["free_run"]) == set(whole.outputs)  # per network, its leaves alone
    assert len(d["state"]["free_run"]["ay"]["theta"]) == fitted_extended.networks_["ay"].n_leaves * whole.stack_.q
    del d["state"]["free_run"]["ay"]
    path.write_text(json.dumps(d))
    with pytest.raises(online_lmn.ModelFileError, match="'ay'"):
        OnlineIdentifier.load(path, fitted_extended)
