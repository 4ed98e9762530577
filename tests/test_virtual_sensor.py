"""Issue 7: a virtual sensor that holds. Free-run training, stable local models, bounded estimates, the equality of
the offline virtual-sensor mode with the online identifier, and the bus never calling nonsense valid."""

import dataclasses
import math

import numpy as np
import pytest

import online_lmn
import online_lmn.regressors
from online_lmn import Flags, OnlineIdentifier, VehicleIdentifier
from online_lmn.envelope import PLAUSIBLE_RANGE, KinematicBand, banded, kinematic_bands, output_bounds
from online_lmn.freerun import free_run
from online_lmn.hbt import fit_hbt
from online_lmn.narx import narx_design
from online_lmn.noe import _Parameterisation, refine_output_error, sensitivities
from online_lmn.regressors import PRESETS
from online_lmn.simulator import NOISE_STD
from online_lmn.stability import ARPart, spectral_radius
from online_lmn.studies import split_train_test

OUTPUTS = ("vx", "ay", "yaw_rate")


@pytest.fixture(scope="module")
def limit_drive():
    """A tyre-saturation drive on which the unconstrained one-step fit of the yaw rate diverges in free run."""
    return split_train_test(online_lmn.simulate(2500, seed=1, scenario="limit"))


@pytest.fixture(scope="module")
def trained(limit_drive):
    return VehicleIdentifier("extended").fit(limit_drive[0])  # the defaults: trained for free run, stable


def _signals(df):
    return {c: df[c].to_numpy(float) for c in ("slip_fl", "slip_fr", "steer") + OUTPUTS}


# the yaw-rate regressors of the previous release's extended preset (no kinematic or same-tick terms)
OLD_YAW = {"terms": ["vx(k-1)", "yaw_rate(k-1)", "yaw_rate(k-2)", "ay(k-1)", "steer(k)", "steer(k-1)", "steer(k-2)",
                     "slip_fl(k)", "slip_fr(k)"], "split": ["vx(k-1)"]}


def test_an_unconstrained_fit_diverges_where_the_new_training_stays_bounded(limit_drive, trained):
    train, test = limit_drive
    spec = online_lmn.regressors.resolve_regressors({"yaw_rate": OLD_YAW})["yaw_rate"]
    sig = _signals(train)
    net, _ = fit_hbt(narx_design(sig, spec, 2), sig["yaw_rate"][2:], max_leaves=15, split_features=spec.split_terms)
    assert spectral_radius(ARPart.from_spec(spec).coefficients(net.theta, net.scale)).max() > 1.0
    old = free_run({"yaw_rate": net}, {"yaw_rate": spec}, _signals(test), ("yaw_rate",), 2).estimate["yaw_rate"]
    y_max = float(test["yaw_rate"].abs().max())
    assert np.nanmax(np.abs(old)) > 10 * y_max  # the old way diverges
    same = VehicleIdentifier({**{o: {"terms": s.names, "split": [s.names[i] for i in s.split_terms]}
                                 for o, s in PRESETS["extended"].items() if o != "yaw_rate"},
                              "yaw_rate": OLD_YAW}).fit(train)  # the new training, the same regressors
    for model in (same, trained):
        for o in OUTPUTS:
            s = model.score(test, "virtual-sensor")[o]
            assert s["max_abs"] <= 1.5 * float(test[o].abs().max()) + 3 * NOISE_STD[o], (o, s)
            net, spec = model.networks_[o], model.specs_[o]
            radius = spectral_radius(ARPart.from_spec(spec).coefficients(net.theta, net.scale))
            assert radius.max() <= 1 - {"vx": 0.001, "ay": 0.02, "yaw_rate": 0.02}[o] + 1e-9
        assert model.score(test, "virtual-sensor")["yaw_rate"]["nmse"] < 0.1


def test_the_whole_network_stays_in_range_on_random_inputs(trained, limit_drive, rng):
    """Stable leaves do not make a stable blend by themselves (the validities and the cross-coupling of ay and yaw
    rate feed back too). 20,000 ticks of random, driver-like steering and slips and a random speed profile inside
    the training range, ay and yaw rate both free-running on each other and with no envelope at all: neither may
    leave its training range by more than a quarter of its span."""
    import pandas as pd
    train = limit_drive[0]
    n = 20_000

    def smooth(lo, hi, width):
        return np.convolve(rng.uniform(lo, hi, n + width), np.ones(width) / width, mode="valid")[:n]
    cols = {c: smooth(train[c].min(), train[c].max(), 20) for c in ("slip_fl", "slip_fr", "steer")}
    cols["vx"] = smooth(train["vx"].min(), train["vx"].max(), 200)
    df = pd.DataFrame({"t": np.arange(n) * 0.1, **cols, "ay": train["ay"].iloc[0], "yaw_rate": 0.0})
    run = free_run(trained.networks_, trained.specs_, {c: df[c].to_numpy() for c in df if c != "t"},
                   ("ay", "yaw_rate"), trained.max_lag_, bounds=None)
    for o in ("ay", "yaw_rate"):
        lo, hi = float(train[o].min()), float(train[o].max())
        est = run.estimate[o][2:]
        assert np.isfinite(est).all()
        assert est.min() >= lo - 0.25 * (hi - lo) and est.max() <= hi + 0.25 * (hi - lo), (o, est.min(), est.max())


def _online_virtual_sensor(ident, test, output):
    """The frozen online identifier over ``test`` with ``output``'s measurement blanked after the warm-up rows (as
    the offline virtual-sensor mode does): that output's estimate of every row."""
    online = OnlineIdentifier(ident, learn=False)
    got = []
    for i, row in enumerate(test.to_dict("records")):
        if i >= ident.max_lag_:
            row[output] = float("nan")
        got.append(online.step(row)[output])
    return got


def test_virtual_sensor_mode_equals_the_online_identifier_with_that_column_blanked(trained, limit_drive):
    test = limit_drive[1].iloc[:400].reset_index(drop=True)
    offline = trained.predict(test, "virtual-sensor")
    lag = trained.max_lag_
    for o in OUTPUTS:
        got = _online_virtual_sensor(trained, test, o)
        values = np.array([e.value for e in got])
        np.testing.assert_allclose(values[lag:], offline[o].to_numpy()[lag:], rtol=0, atol=1e-9)
        assert all(e.mode == "virtual-sensor" for e in got[lag:])


def test_where_the_tyres_saturate_the_tree_schedules_on_their_utilisation(trained, fitted_extended,
                                                                          fitted_extended_unmirrored):
    """The extended preset offers a speed axis and a tyre-utilisation axis (|ay(k)|, |vx(k) yaw_rate(k)|): the
    HBT divides a tyre-saturation drive first by utilisation, the default drive (below 0.6 g) first by speed, and
    on the default drive alone (not mirrored, half the rows) by speed only."""
    plain = fitted_extended_unmirrored
    for out, axis in (("ay", "|vx(k)*yaw_rate(k)|"), ("yaw_rate", "|ay(k)|")):
        assert trained.summary()[out]["splits"][0]["name"] == axis
        assert fitted_extended.summary()[out]["splits"][0]["name"] == "vx(k-1)"
        assert {s["name"] for s in plain.summary()[out]["splits"]} == {"vx(k-1)"}


@pytest.mark.parametrize("free", [("ay", "yaw_rate"), OUTPUTS])
def test_free_runs_of_outputs_that_read_each_other_equal_the_online_identifier(trained, limit_drive, free):
    """ay and the yaw rate read each other's value of the same tick; with both sensors out, ay (estimated first)
    reads the yaw rate's previous estimate, offline (``free_run``) and online alike, and never a measurement."""
    test = limit_drive[1].iloc[:400].reset_index(drop=True)
    lag = trained.max_lag_
    bounds = trained.bounds_
    signals = _signals(test)
    offline = free_run(trained.networks_, trained.specs_, signals, free, lag, bounds).estimate
    scrambled = {**signals, **{o: signals[o] + np.where(np.arange(len(test)) >= lag, 5.0, 0.0) for o in free}}
    cheat = free_run(trained.networks_, trained.specs_, scrambled, free, lag, bounds).estimate
    online = OnlineIdentifier(trained, learn=False)
    got = []
    for i, row in enumerate(test.to_dict("records")):
        if i >= lag:
            row.update({o: float("nan") for o in free})
        got.append(online.step(row))
    for o in free:
        assert np.array_equal(offline[o][lag:], cheat[o][lag:])  # the blanked measurements are never read
        values = np.array([e[o].value for e in got])
        np.testing.assert_allclose(values[lag:], offline[o][lag:], rtol=0, atol=1e-9)
        assert all(e[o].mode == "virtual-sensor" for e in got[lag:])
    if set(free) == set(OUTPUTS):
        np.testing.assert_allclose(trained.predict(test, "simulation")["ay"].to_numpy()[lag:], offline["ay"][lag:],
                                   rtol=0, atol=1e-12)


def test_sensitivities_are_the_jacobian_of_the_free_run(limit_drive, rng):
    """The analytic Jacobian of output-error training (the sensitivity recursion, through the reflection
    parameterisation) against central differences, for a network scheduled by its own lag (vx) and one that is
    not (ay)."""
    train = limit_drive[0].iloc[:500].reset_index(drop=True)
    sig = _signals(train)
    ident = VehicleIdentifier("extended", training="one-step", max_leaves=4, criterion="max_leaves").fit(train)
    for o in ("vx", "ay"):
        net, spec = ident.networks_[o], ident.specs_[o]
        par = _Parameterisation(net.theta, ARPart.from_spec(spec), net.scale, 0.98, np.ones(net.theta.shape, bool))
        v = par.to_vector(net.theta)

        def run(v, net=net, spec=spec, o=o, par=par):
            theta, _ = par.theta(v)
            return free_run({o: net.with_theta(theta)}, {o: spec}, sig, (o,), 2, None, linearise=o)
        fr = run(v)
        jac = par.chain(sensitivities(fr.linearisation), par.theta(v)[1])
        for i in rng.choice(v.size, 8, replace=False):
            e = np.zeros_like(v)
            e[i] = 1e-6
            fd = (run(v + e).estimate[o][2:] - run(v - e).estimate[o][2:]) / 2e-6
            np.testing.assert_allclose(jac[:, i], fd, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(fd).max()))


def test_output_error_training_improves_the_free_run_and_is_never_worse(limit_drive):
    train = limit_drive[0]
    sig = _signals(train)
    ident = VehicleIdentifier("extended", training="one-step").fit(train)
    bounds = ident.bounds_
    for o in ("ay", "yaw_rate"):
        res = refine_output_error(ident.networks_[o], ident.specs_[o], sig, 2, bounds, 0.98)
        assert res.cost_end <= res.cost_start
        a = ARPart.from_spec(ident.specs_[o]).coefficients(res.theta, ident.networks_[o].scale)
        assert spectral_radius(a).max() <= 0.98 + 1e-9
    assert res.cost_end < 0.8 * res.cost_start  # on this drive it helps the yaw rate substantially
    # a long drive is trained on evenly spaced segments (each its own free run): still never worse, still stable
    seg = refine_output_error(ident.networks_["yaw_rate"], ident.specs_["yaw_rate"], sig, 2, bounds, 0.98,
                              max_rows=600, segment_rows=200)
    assert seg.cost_end <= seg.cost_start
    from online_lmn.noe import _segments
    assert _segments(1750, 2, 600, 200) == [(0, 0, 202), (0, 774, 976), (0, 1548, 1750)]  # 3 x 200 estimated rows
    assert _segments(500, 2, 600, 200) == [(0, 0, 500)]


def test_output_error_training_keeps_its_row_budget_however_many_drives():
    """Several drives share ``max_rows``: whole while they fit, evenly spaced segments beyond. (It used to be one
    segment per drive at least: a hundred drives took 100 x 1500 rows, a 150k-row Jacobian and its SVD at every
    iteration.)"""
    from online_lmn.noe import _segments
    assert _segments([1400, 1400], 2, 6000, 1500) == [(0, 0, 1400), (1, 0, 1400)]
    assert _segments([1750], 2, 600, 200) == _segments(1750, 2, 600, 200)  # a list of one drive is the drive
    for lengths in ([2500] * 100, [2500] * 6, [800] * 20, [2, 5000, 1, 900] * 5):
        runs = _segments(lengths, 2, 6000, 1500)
        rows = [b - a - 2 for _, a, b in runs]
        assert 0.85 * 6000 <= sum(rows) <= 6000 and max(rows) <= 1500, (lengths[:4], runs)
        assert all(0 <= a < b <= lengths[d] for d, a, b in runs) and len(set(runs)) == len(runs)
    assert [d for d, _, _ in _segments([2500] * 100, 2, 6000, 1500)] == [0, 33, 66, 99]  # spread over them all


def test_estimates_stay_in_the_envelope_and_are_flagged(limit_drive):
    train, test = limit_drive
    ident = VehicleIdentifier("extended", training="one-step", plausible_range={"ay": (-3.0, 3.0)}).fit(train)
    assert ident.bounds_["ay"] == (-3.0, 3.0) and ident.bounds_["vx"][0] >= 0.0
    s = ident.score(test, "one-step")["ay"]
    assert s["max_abs"] <= 3.0 and s["saturated"] > 0
    online = OnlineIdentifier(ident, learn=False)
    flagged = 0
    for row in test.to_dict("records")[:300]:
        e = online.step(row)["ay"]
        if e.mode == "warmup":
            continue
        assert -3.0 <= e.value <= 3.0
        if e.flags & Flags.IMPLAUSIBLE:
            flagged += 1
            assert not e.valid
        else:
            assert e.valid
    assert flagged > 0 and online.counters_["implausible"] == flagged


def test_envelope_of_the_training_range():
    b = output_bounds({"ay": (-2.0, 4.0), "vx": (10.0, 20.0), "yaw_rate": (-0.3, 0.1)})
    # ay and the yaw rate count for both directions of turn: (-2, 4) is taken as (-4, 4), widened by 25 % of 8
    assert b["ay"] == (-6.0, 6.0) and b["yaw_rate"] == pytest.approx((-0.45, 0.45))
    assert b["vx"] == (7.5, 22.5)  # vx has no mirror image
    assert output_bounds({"ay": (-2.0, 4.0)})["yaw_rate"] == PLAUSIBLE_RANGE["yaw_rate"]
    assert output_bounds({"vx": (1.0, 80.0)})["vx"] == (0.0, 90.0)  # the physical range caps the widened one
    with pytest.raises(online_lmn.ConfigurationError, match="plausible_range"):
        output_bounds(None, {"ay": (3, -3)})


def test_a_turn_the_training_drive_took_only_gently_is_not_clipped():
    """This training drive's right turns stayed within 1.33 m/s^2, its left turns reached 1.90; the test part turns
    right at 2.21. Taken as it came, the training range (widened by 25 % of its span) clipped the ay virtual sensor
    there; mirrored, the envelope knows the car turns right as hard as it turned left."""
    train, test = split_train_test(online_lmn.simulate(1000, seed=7))
    assert -train["ay"].min() < 0.75 * train["ay"].max() and test["ay"].min() < -1.15 * train["ay"].max()
    ident = VehicleIdentifier("extended").fit(train)
    lo, hi = ident.bounds_["ay"]
    assert lo == -hi and hi == pytest.approx(1.5 * train["ay"].abs().max())
    assert ident.bounds_["yaw_rate"][0] == -ident.bounds_["yaw_rate"][1]
    assert ident.score(test, "virtual-sensor")["ay"]["saturated"] == 0


def test_at_town_speeds_the_yaw_rate_virtual_sensor_reads_the_steerings_kinematic_yaw_rate():
    """At 4-14 m/s ay(k)/vx(k) carries the ay sensor's noise over vx, several times the yaw-rate sensor's own; the
    preset's steer(k)*vx(k) (Ackermann, r = vx delta / L) is noise-free. On this town drive the yaw rate's virtual
    sensor with it has well under the error it has without it (0.39 x when written)."""
    train, test = split_train_test(online_lmn.simulate(1200, seed=7, scenario="city"))
    spec = PRESETS["extended"]["yaw_rate"]
    assert str(spec.terms[-1]) == "steer(k)*vx(k)"
    rmse = {}
    for name, s in (("with", spec), ("without", dataclasses.replace(spec, terms=spec.terms[:-1]))):
        ident = VehicleIdentifier({"yaw_rate": s}).fit(train)
        rmse[name] = ident.score(test, "virtual-sensor")["yaw_rate"]["rmse"]
    assert rmse["with"] < 0.6 * rmse["without"]


def test_the_kinematic_band_is_the_training_drives_largest_lateral_velocity_transient(trained, limit_drive):
    train = limit_drive[0]
    vx = np.maximum(train["vx"].to_numpy(), 1.0)
    dev = {"yaw_rate": np.abs(train["yaw_rate"] - train["ay"] / vx).max(),
           "ay": np.abs(train["ay"] - train["vx"] * train["yaw_rate"]).max()}
    assert trained.kinematic_band_ == pytest.approx({o: 1.5 * d for o, d in dev.items()}, rel=1e-12)
    band = KinematicBand(0.2, -2.5, 2.5)
    assert banded(-1.0, 1.0, 0.5, band) == pytest.approx((0.3, 0.7))
    # a partner beyond the envelope stretches it, to the partner less BAND_SHORTFALL of the width (0.05)
    assert banded(-1.0, 1.0, 2.0, band) == pytest.approx((1.8, 1.95))
    assert banded(-1.0, 1.0, -1.04, band) == pytest.approx((-1.0, -0.84))  # beyond by under 0.05: no stretch
    assert banded(-1.0, 1.0, -1.1, band) == pytest.approx((-1.05, -0.9))
    assert banded(-1.0, 1.0, 2.1, KinematicBand(0.2, -2.0, 2.0)) == pytest.approx((1.9, 2.0))  # physics caps it
    assert banded(-1.0, 1.0, 2.5, KinematicBand(0.2, -2.0, 2.0)) == (-1.0, 1.0)  # band beyond the physical range
    assert banded(-1.0, 1.0, math.nan, band) == (-1.0, 1.0)
    assert kinematic_bands({"yaw_rate": 0.2}, {"yaw_rate": (-2.0, 2.0)}) == {"yaw_rate": (0.2, -2.0, 2.0)}
    back = VehicleIdentifier.from_dict(trained.to_dict())
    assert back.kinematic_band_ == trained.kinematic_band_
    old = trained.to_dict()
    del old["kinematic_band"]  # a file written before the band: the envelope alone
    assert VehicleIdentifier.from_dict(old).kinematic_band_ == {}


def test_a_narrow_kinematic_band_binds_alike_offline_and_online_and_is_never_valid(trained, limit_drive):
    """With a band of 0.01 rad/s (this drive's spins make the fitted one 0.45), the yaw rate's virtual sensor is
    saturated to ``ay/vx +- width`` on many rows: the offline virtual-sensor mode and the online identifier (yaw-rate
    column blanked) give the same estimates, and every saturated one is flagged implausible, never valid. (Without
    the correction of online_lmn.observer, which would pull most of these estimates back inside the band itself.)"""
    narrow = VehicleIdentifier.from_dict(trained.to_dict()).set_params(observer=False)
    narrow.kinematic_band_ = {"yaw_rate": 0.01}
    test = limit_drive[1].iloc[:400].reset_index(drop=True)
    lag = narrow.max_lag_
    offline = narrow.predict(test, "virtual-sensor")["yaw_rate"].to_numpy()
    partner = test["ay"].to_numpy() / np.maximum(test["vx"].to_numpy(), 1.0)
    w = narrow.kinematic_band_["yaw_rate"]
    lo, hi = narrow.bounds_["yaw_rate"]
    assert np.all(np.abs(offline[lag:] - partner[lag:]) <= w + 1e-12)
    got = _online_virtual_sensor(narrow, test, "yaw_rate")
    np.testing.assert_allclose([e.value for e in got[lag:]], offline[lag:], rtol=0, atol=1e-9)
    on_edge = [abs(abs(e.value - p) - w) < 1e-9 and lo < e.value < hi for e, p in zip(got[lag:], partner[lag:])]
    flagged = [bool(e.flags & Flags.IMPLAUSIBLE) for e in got[lag:]]
    assert sum(flagged) > 20 and on_edge == flagged and not any(e.valid for e, f in zip(got[lag:], flagged) if f)
    assert narrow.score(test, "virtual-sensor")["yaw_rate"]["saturated"] == sum(flagged)


def test_a_virtual_sensor_follows_its_measured_partner_beyond_the_training_range():
    """This drive's test part turns harder (2.21 m/s^2) than its training part did (1.90); with no widening of the
    training range (``range_margin=0``) the envelope of ay ends at 1.90. The measured yaw rate and vx say where the
    car is: there ay's virtual sensor follows, up to vx r less a quarter of the band, rather than being held at the
    training range, and it is valid (not implausible, but flagged as extrapolating) on those rows, offline and online
    alike."""
    train, test = split_train_test(online_lmn.simulate(1000, seed=7))
    ident = VehicleIdentifier("extended", range_margin=0.0).fit(train)
    hi = ident.bounds_["ay"][1]
    assert hi == pytest.approx(train["ay"].abs().max()) and test["ay"].abs().max() > 1.1 * hi
    pred = ident.predict(test, "virtual-sensor")["ay"].to_numpy()
    s = ident.score(test, "virtual-sensor")["ay"]
    envelope_only = VehicleIdentifier.from_dict(ident.to_dict())
    envelope_only.kinematic_band_ = {}
    clipped = envelope_only.score(test, "virtual-sensor")["ay"]
    assert clipped["max_abs"] == pytest.approx(hi) and s["max_abs"] > hi + 0.1
    assert s["rmse"] < 0.95 * clipped["rmse"] and s["saturated"] < clipped["saturated"]
    lag = ident.max_lag_
    got = _online_virtual_sensor(ident, test, "ay")
    np.testing.assert_allclose([e.value for e in got[lag:]], pred[lag:], rtol=0, atol=1e-9)
    beyond = [e for e in got[lag:] if abs(e.value) > hi + 1e-9]
    assert len(beyond) >= 5 and sum(e.valid for e in beyond) >= 3
    assert all(e.valid == (not e.flags & Flags.IMPLAUSIBLE) for e in beyond)
    # valid out there, and flagged as extrapolating: its regressors lie beyond the training range (one saturated to
    # the envelope may not, since with the mirror image the ranges hold both directions of turn)
    assert all(e.flags & Flags.EXTRAPOLATION for e in beyond if e.valid)


def test_the_kinematic_band_catches_the_yaw_rate_virtual_sensor_in_a_spin():
    """On this tyre-saturation drive of the front-wheel-drive car the car spins: turning right at 9 m/s^2 while the
    driver counter-steers left, the yaw rate's virtual sensor (the local models extrapolating) gets the sign wrong
    (+0.2 rad/s where the car yaws at -0.48; +0.47 where it yaws at -0.36 when leaves needed only two rows per
    parameter). Held to within the band of ay/vx, its RMSE is well under what it is without the band: 0.71 x (0.057
    against 0.080 rad/s; 0.58 x, 0.063 against 0.111, with two rows per parameter)."""
    train, test = split_train_test(online_lmn.simulate(2500, seed=1006, scenario="limit"))
    ident = VehicleIdentifier("extended").fit(train)
    with_band = ident.score(test, "virtual-sensor")["yaw_rate"]
    ident.kinematic_band_ = {}
    without = ident.score(test, "virtual-sensor")["yaw_rate"]
    assert with_band["rmse"] < 0.8 * without["rmse"] and with_band["saturated"] > without["saturated"]


def _unstable_model(ident):
    """A copy whose ay leaves got the AR part ay(k) = 1.06 ay(k-1) (as a corrupt or hand-edited model might): one
    step ahead it is a few per cent off, but its virtual sensor runs away exponentially."""
    bad = VehicleIdentifier.from_dict(ident.to_dict())
    net, spec = bad.networks_["ay"], bad.specs_["ay"]
    part = ARPart.from_spec(spec)
    a = part.coefficients(net.theta, net.scale)
    a[:, 0], a[:, 1] = 1.06, 0.0
    bad.networks_["ay"] = net.with_theta(part.with_coefficients(net.theta, net.scale, a))
    return bad


def test_an_implausible_virtual_sensor_recovers_when_its_measurement_returns(limit_drive):
    """The runaway virtual sensor is saturated and invalid while its sensor is out; once the measurement returns,
    its lags are measured again and within ``max_lag`` ticks the estimates are exactly the model's plain one-step
    estimates: nothing of the runaway remains."""
    train, test = limit_drive
    bad = _unstable_model(VehicleIdentifier("extended", training="one-step").fit(train))
    online = OnlineIdentifier(bad, learn=False)
    rows = test.iloc[:300].to_dict("records")
    lo, hi = bad.bounds_["ay"]
    history = []
    for i, row in enumerate(rows):
        if 50 <= i < 150:
            row = dict(row, ay=float("nan"))
        history.append(online.step(row)["ay"])
    gone = [e for e in history[50:150] if e.flags & Flags.IMPLAUSIBLE]
    assert len(gone) > 20 and all(not e.valid and lo <= e.value <= hi for e in gone)
    first = 150 + bad.max_lag_
    one_step = bad.predict(test.iloc[:300], "one-step")["ay"].to_numpy()
    np.testing.assert_allclose([e.value for e in history[first:]], one_step[first:], rtol=0, atol=1e-9)
    assert all(e.mode == "one-step" for e in history[first:])
    assert all(e.valid == bool(lo < e.value < hi) for e in history[first:])  # one step ahead: no kinematic band
    assert any(e.valid for e in history[first:])


def test_an_implausible_estimate_is_never_marked_valid_on_the_bus(limit_drive):
    """Virtual bus, our DBC: replay a drive whose ay measurement is missing for 100 cycles, serve it with the
    runaway model, decode the published LMN_ESTIMATE frames."""
    from online_lmn.canbus.demo import bus_round_trip
    train, test = limit_drive
    bad = _unstable_model(VehicleIdentifier("extended", training="one-step").fit(train))
    drive = test.iloc[:300].reset_index(drop=True).copy()
    drive.loc[50:149, "ay"] = float("nan")
    trip = bus_round_trip(bad, drive, learn=False)
    assert trip["ticks_lost"] == 0
    ref = trip["reference"]
    implausible = (ref["ay_flags"].to_numpy() & int(Flags.IMPLAUSIBLE)) != 0
    published_valid = np.array([e["AY_EST_VALID"] for e in trip["estimates"]]) == 1
    assert implausible.sum() > 10
    assert not (published_valid & implausible[:len(published_valid)]).any()
    values = np.array([e["AY_EST"] for e in trip["estimates"]])
    assert np.all(np.abs(values[published_valid]) <= PLAUSIBLE_RANGE["ay"][1])
    assert (ref["ay_mode"].to_numpy()[152:] == "one-step").all()  # measured again: one-step again


def test_adversarial_updates_are_projected_back_to_stability(limit_drive):
    """Measurements that only an unstable leaf explains (an exploding ay) pull the RLS towards AR coefficients
    beyond 1; every update is projected back, flagged and counted, and the model stays stable."""
    train, test = limit_drive
    ident = VehicleIdentifier("extended", training="one-step").fit(train)
    online = OnlineIdentifier(ident, forgetting=0.95, min_excitation=0.0)
    st = online.stack_
    k_ay = online.outputs.index("ay")
    leaves = np.arange(st.leaf_slices[k_ay].start, st.leaf_slices[k_ay].stop)
    rows = test.to_dict("records")
    ay = 0.5
    projected = 0
    for i in range(600):
        row = dict(rows[i % len(rows)])
        ay = ay * 1.08 if abs(ay) < 12 else 0.5  # grows by 8 % a tick: a pole at 1.08
        row["ay"] = ay
        e = online.step(row)["ay"]
        projected += bool(e.flags & Flags.PROJECTED)
        a = st.ar_coefficients(online.leaves_.theta_[leaves], leaves)
        assert spectral_radius(a).max() <= 0.98 + 1e-9
    assert projected > 0 and online.counters_["projected_updates"] >= projected
    assert np.isfinite(online.leaves_.theta_).all() and math.isfinite(online.leaves_.P_.sum())
