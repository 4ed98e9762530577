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
    assert OnlineIdentifier(fitted_extended).training == "one-step"  # the default, whatever the model's training
    with pytest.raises(online_lmn.ConfigurationError, match="training"):
        OnlineIdentifier(fitted_extended, training="free-run")
    test = train_test[1].iloc[:200].reset_index(drop=True)
    a = OnlineIdentifier(fitted_extended, training="simulation").run(test)
    b = OnlineIdentifier(fitted_extended).run(test)
    assert not np.array_equal(a["yaw_rate"].to_numpy()[50:], b["yaw_rate"].to_numpy()[50:])  # they learn apart
    # switched mid-drive, the parallel model begins again from the history at the next tick
    online = OnlineIdentifier(fitted_extended, training="one-step")
    prequential(online, test.iloc[:50])
    assert not online.parallel_.learned  # no parallel model runs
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


def test_a_state_resumes_the_parallel_model_bit_for_bit(fitted_extended, train_test, tmp_path):
    rows = train_test[1].iloc[:300].to_dict("records")
    whole = OnlineIdentifier(fitted_extended, training={"ay": "simulation", "yaw_rate": "simulation"})
    ref = [whole.step(r) for r in rows]
    first = OnlineIdentifier(fitted_extended, training={"ay": "simulation", "yaw_rate": "simulation"})
    got = [first.step(r) for r in rows[:150]]
    path = tmp_path / "state.json"
    first.save(path)
    resumed = OnlineIdentifier.load(path, fitted_extended)
    got += [resumed.step(r) for r in rows[150:]]
    assert got == ref
    assert np.array_equal(resumed.parallel_.estimates, whole.parallel_.estimates, equal_nan=True)  # vx: none
    assert np.array_equal(resumed.leaves_.theta_, whole.leaves_.theta_)
    # a state written before the parallel model (version 2) learned by equation error, and resumes so
    d = json.loads(path.read_text())
    assert d["version"] == 3 and d["params"]["training"] == {"ay": "simulation", "yaw_rate": "simulation"}
    assert resumed.parallel_.learned == {"ay", "yaw_rate"}
    del d["params"]["training"], d["state"]["parallel"]
    path.write_text(json.dumps(dict(d, version=2)))
    old = OnlineIdentifier.load(path, fitted_extended)
    assert old.training == "one-step" and not old.parallel_.learned
    assert math.isfinite(old.step(rows[150])["ay"].value)
