"""Fitting and scoring on several drives: lags never cross a boundary, hold-outs are per drive, errors pool."""

import json

import numpy as np
import pytest

from online_lmn import DataValidationError, VehicleIdentifier
from online_lmn.identifier import _stacked_design
from online_lmn.narx import narx_design
from online_lmn.regressors import max_lag, resolve_regressors
from online_lmn.simulator import simulate


def _params(model) -> str:
    d = model.to_dict()
    for o in d["outputs"].values():
        o["training"] = None  # (timings)
    return json.dumps(d, sort_keys=True)


@pytest.fixture(scope="module")
def drives():
    return [simulate(600, seed=s) for s in (21, 22)]


@pytest.mark.parametrize("training", ["one-step", "simulation"])
def test_a_list_of_one_drive_fits_exactly_as_the_drive(train_test, training):
    train = train_test[0].iloc[:900]
    a = VehicleIdentifier("paper", training=training).fit(train)
    b = VehicleIdentifier("paper", training=training).fit([train])
    assert _params(a) == _params(b)


def test_no_lag_reaches_across_a_drive_boundary(drives):
    """A step of +20 m/s in vx and a jump in every other signal between the drives: if a regressor row spanned the
    boundary it would see it. With one leaf, the information matrix R'R over both drives is exactly the sum of
    each drive's own, and the residual stays at the noise level."""
    a = drives[0]
    b = drives[1].copy()
    b["vx"] += 20.0
    b["ay"] += 3.0
    b["yaw_rate"] += 0.3
    b.attrs["allow_implausible"] = True  # (ay is no longer about vx * yaw_rate: a check would refuse the drive)
    both = VehicleIdentifier("paper", training="one-step", max_leaves=1, criterion="aicc").fit([a, b])
    spec = both.specs_["vx"]
    lag = both.max_lag_
    parts = [{c: d[c].to_numpy(float) for c in d.columns if c != "t"} for d in (a, b)]
    u = [narx_design(p, spec, lag) for p in parts]
    assert both.n_train_ == 1200 and both.n_drives_ == 2
    info = both.leaf_information_["vx"][0]
    assert info[0, 0] == pytest.approx(len(u[0]) + len(u[1]))  # rows: no boundary row, none lost
    net = both.networks_["vx"]
    expected = sum(np.column_stack([np.ones(len(x)), net.transform(x)]).T
                   @ np.column_stack([np.ones(len(x)), net.transform(x)]) for x in u)
    np.testing.assert_allclose(info, expected, rtol=1e-10)
    joined = b.copy()
    joined["t"] += a["t"].iloc[-1] + 0.1
    import pandas as pd
    crossed = pd.concat([a, joined], ignore_index=True)
    crossed.attrs["allow_implausible"] = True
    crossed = VehicleIdentifier("paper", training="one-step", max_leaves=1, criterion="aicc").fit(crossed)
    assert both.noise_var_["vx"] < 0.2 * crossed.noise_var_["vx"]  # the one boundary row a crossing fit sees


def test_hold_out_is_taken_per_drive_in_time_order(drives):
    spec = resolve_regressors("paper")["ay"]
    lag = max_lag(resolve_regressors("paper"))
    parts = [{c: d[c].to_numpy(float) for c in d.columns if c != "t"} for d in drives]
    u, y, n_hold = _stacked_design(parts, spec, lag, lambda n: n // 5)
    n = [len(p["ay"]) - lag for p in parts]
    assert n_hold == n[0] // 5 + n[1] // 5 and len(y) == sum(n)
    k0, k1 = n[0] - n[0] // 5, n[1] - n[1] // 5
    np.testing.assert_array_equal(y[:k0], parts[0]["ay"][lag:lag + k0])  # drive 0's head, then drive 1's
    np.testing.assert_array_equal(y[k0:k0 + k1], parts[1]["ay"][lag:lag + k1])
    np.testing.assert_array_equal(y[k0 + k1:k0 + k1 + n[0] // 5], parts[0]["ay"][lag + k0:])  # then the tails
    np.testing.assert_array_equal(y[-(n[1] // 5):], parts[1]["ay"][lag + k1:])


def test_scores_over_several_drives_pool_the_errors(fitted_paper, drives):
    for mode in ("one-step", "virtual-sensor"):
        pooled = fitted_paper.score(drives, mode)
        each = [fitted_paper.score(d, mode) for d in drives]
        for o, s in pooled.items():
            assert s["n"] == sum(e[o]["n"] for e in each)
            sse = sum(e[o]["rmse"] ** 2 * e[o]["n"] for e in each)
            assert s["rmse"] == pytest.approx(np.sqrt(sse / s["n"]), rel=1e-12)
            assert s["max_abs"] == max(e[o]["max_abs"] for e in each)


def test_a_bad_drive_in_the_list_is_named():
    good = simulate(300, seed=3)
    bad = good.drop(columns=["steer"])
    with pytest.raises(DataValidationError, match="training drive 1"):
        VehicleIdentifier("paper").fit([good, bad])
    with pytest.raises(DataValidationError, match="no drives"):
        VehicleIdentifier("paper").fit([])
