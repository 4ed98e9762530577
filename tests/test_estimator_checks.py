"""One uniform check suite over every learner (as river's and scikit-learn's): unfitted use raises, fit leaves its
input untouched, the same data give the same model, predict does not change the model, clone gives a fresh one."""

import copy
import json

import numpy as np
import pytest

import online_lmn
from online_lmn import NotFittedError, OnlineIdentifier, VehicleIdentifier
from online_lmn.baselines import MLPIdentifier, linear_arx


def _learners():
    yield "lmn-paper", lambda: VehicleIdentifier("paper")
    yield "lmn-extended", lambda: VehicleIdentifier("extended", max_leaves=6)
    yield "lmn-aicc", lambda: VehicleIdentifier("paper", criterion="aicc", max_leaves=5)
    yield "arx", lambda: linear_arx("extended")
    yield "mlp", lambda: MLPIdentifier("paper", max_iter=200, n_seeds=1)


LEARNERS = list(_learners())


@pytest.fixture(scope="module")
def drive():
    return online_lmn.simulate(500, seed=11)


def _outputs(model, df):
    pred = model.predict(df)
    return {c: pred[c].to_numpy() for c in ("vx", "ay", "yaw_rate")}


@pytest.mark.parametrize("name, make", LEARNERS, ids=[n for n, _ in LEARNERS])
def test_uniform_checks(name, make, drive):
    if name == "mlp":
        pytest.importorskip("sklearn")
    model = make()
    with pytest.raises(NotFittedError):
        model.predict(drive)
    before = drive.copy(deep=True)
    model.fit(drive.iloc[:350])
    assert drive.equals(before)  # inputs untouched
    a = _outputs(model, drive.iloc[350:])
    again = make().fit(drive.iloc[:350])  # same data, same model
    b = _outputs(again, drive.iloc[350:])
    for c in a:
        np.testing.assert_array_equal(a[c], b[c])
    snapshot = copy.deepcopy(model.__dict__.get("networks_")) if name != "mlp" else None
    model.predict(drive.iloc[350:], mode="simulation")
    if snapshot is not None:
        assert all(model.networks_[k].to_dict() == snapshot[k].to_dict() for k in snapshot)  # predict is pure
    fresh = model.clone()
    assert fresh.get_params() == model.get_params() and not hasattr(fresh, "networks_")
    scores = model.score(drive.iloc[350:])
    assert all(np.isfinite(s["rmse"]) and s["n"] > 0 for s in scores.values())


def test_online_learner_checks(drive):
    ident = VehicleIdentifier("paper").fit(drive.iloc[:350])
    rows = drive.iloc[350:].to_dict("records")
    before = [dict(r) for r in rows]
    a = OnlineIdentifier(ident)
    out_a = [a.step(r) for r in rows]
    assert rows == before  # samples untouched
    b = a.clone()
    out_b = [b.step(r) for r in rows]
    assert out_a == out_b  # clone starts afresh, and the same ticks give the same estimates
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    with pytest.raises(NotFittedError, match="fitted"):  # the one not-fitted error, as every learner raises
        OnlineIdentifier(VehicleIdentifier())
    with pytest.raises(online_lmn.ConfigurationError, match="not of a MLPIdentifier"):
        OnlineIdentifier(MLPIdentifier("paper", max_iter=20, n_seeds=1).fit(online_lmn.simulate(200, seed=1)))
