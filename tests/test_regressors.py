import dataclasses

import numpy as np
import pytest

from online_lmn import ConfigurationError
from online_lmn.narx import narx_design
from online_lmn.regressors import PRESETS, resolve_regressors


def test_paper_preset_is_exactly_table_1():
    table1 = {
        "vx": ["vx(k-1)", "slip_fr(k-1)", "slip_fr(k-2)", "slip_fl(k-1)", "slip_fl(k-2)", "steer(k-1)"],
        "ay": ["ay(k-1)", "slip_fr(k-1)", "slip_fr(k-2)", "slip_fl(k-1)", "slip_fl(k-2)", "steer(k-1)"],
        "yaw_rate": ["yaw_rate(k-1)", "slip_fr(k-1)", "slip_fr(k-2)", "slip_fl(k-1)", "slip_fl(k-2)", "steer(k-1)"],
    }
    specs = resolve_regressors("paper")
    assert {k: v.names for k, v in specs.items()} == table1
    assert all(s.split_terms is None for s in specs.values())


def test_narx_design_picks_lagged_values():
    n = 10
    sig = {c: np.arange(n) * (i + 1.0) for i, c in enumerate(["slip_fl", "slip_fr", "steer", "vx", "ay",
                                                                "yaw_rate"])}
    spec = PRESETS["paper"]["vx"]
    u = narx_design(sig, spec, start=2)
    assert u.shape == (8, 6)
    k = 5  # row of sample k = 5 is row index 3
    assert list(u[k - 2]) == [sig["vx"][4], sig["slip_fr"][4], sig["slip_fr"][3], sig["slip_fl"][4],
                              sig["slip_fl"][3], sig["steer"][4]]


def test_custom_regressors_from_strings():
    specs = resolve_regressors({"ay": {"terms": ["ay(k-1)", "steer(k)", "vx(k-1)"], "split": ["vx(k-1)"]}})
    assert specs["ay"].names == ["ay(k-1)", "steer(k)", "vx(k-1)"]
    assert specs["ay"].split_terms == (2,)


@pytest.mark.parametrize("bad", [{"ay": ["ay(k)"]}, {"ay": ["speed(k-1)"]}, {"ax": ["vx(k-1)"]},
                                 {"ay": ["ay[k-1]"]}, "bogus", {"ay": ["ay(k-1)", "ay(k-1)"]}])
def test_bad_regressors_raise(bad):
    with pytest.raises(ConfigurationError):
        resolve_regressors(bad)


@pytest.mark.parametrize("bad, what", [({"ay": "ay(k-1)"}, "ay"), ({"ay": {"terms": "ay(k-1)"}}, "ay: terms"),
                                       ({"ay": {"terms": ["ay(k-1)"], "split": "ay(k-1)"}}, "ay: split")])
def test_terms_that_are_not_a_list_are_named(bad, what):
    """A term alone where a list belongs is an error that says so (iterated, its letters would be the terms)."""
    with pytest.raises(ConfigurationError, match=rf"^{what}: the terms must be a list, .* got 'ay\(k-1\)'$"):
        resolve_regressors(bad)


def test_product_and_quotient_terms():
    specs = resolve_regressors({"yaw_rate": ["yaw_rate(k-1)", "ay(k-1)/vx(k-1)", "vx(k-1)*steer(k)"]})
    t = specs["yaw_rate"].terms
    assert [str(x) for x in t] == ["yaw_rate(k-1)", "ay(k-1)/vx(k-1)", "vx(k-1)*steer(k)"]
    assert t[1].parts == (("ay", 1, 1), ("vx", 1, -1)) and not t[1].plain and t[0].plain
    from online_lmn.regressors import RegressorSpec
    assert RegressorSpec.from_dict(specs["yaw_rate"].to_dict()) == specs["yaw_rate"]
    for bad in (["ay(k-1)/yaw_rate(k-1)"], ["yaw_rate(k-1)*vx(k-1)"], ["yaw_rate(k)"], ["ay(k-1)**vx(k-1)"]):
        with pytest.raises(ConfigurationError):
            resolve_regressors({"yaw_rate": bad})


def test_same_tick_outputs_are_evaluated_in_order_and_a_cycle_is_broken_where_listed():
    from online_lmn.regressors import deferred_reads, evaluation_order, with_deferred_at_previous_tick
    ext = PRESETS["extended"]
    assert evaluation_order(ext) == ["vx", "ay", "yaw_rate"]  # both read vx(k); ay and the yaw rate each other's
    assert "ay(k)/vx(k)" in ext["yaw_rate"].names and "vx(k)*yaw_rate(k)" in ext["ay"].names
    assert deferred_reads(ext) == {"vx": set(), "ay": {"yaw_rate"}, "yaw_rate": set()}
    late = with_deferred_at_previous_tick(ext["ay"], {"yaw_rate"})
    assert late.names[-3:] == ["yaw_rate(k-1)", "vx(k)*yaw_rate(k-1)", "|vx(k)*yaw_rate(k-1)|"]  # vx(k) stays
    assert late.names[:-3] == ext["ay"].names[:-3] and late.split_terms == ext["ay"].split_terms
    # the first listed goes first, whatever the names
    cyc = resolve_regressors({"yaw_rate": ["yaw_rate(k-1)", "ay(k)"], "ay": ["ay(k-1)", "yaw_rate(k)"]})
    assert evaluation_order(cyc) == ["yaw_rate", "ay"] and deferred_reads(cyc)["yaw_rate"] == {"ay"}
    # a chain is ordered whatever the listing: vx reads ay(k), ay reads the yaw rate's
    chain = {"vx": ["vx(k-1)", "ay(k)"], "ay": ["ay(k-1)", "yaw_rate(k)"], "yaw_rate": ["yaw_rate(k-1)"]}
    assert evaluation_order(resolve_regressors(chain)) == ["yaw_rate", "ay", "vx"]
    # ay's same-tick value read by yaw_rate (after it) and, in a cycle, by vx (before it): one value cannot be two
    with pytest.raises(ConfigurationError, match="read by .* estimated before it, and by .* after it"):
        resolve_regressors({"vx": ["vx(k-1)", "ay(k)"], "ay": ["ay(k-1)", "vx(k)"],
                            "yaw_rate": ["yaw_rate(k-1)", "ay(k)"]})


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("output", ["ay", "yaw_rate"])
def test_kinematic_terms_batch_and_tick_by_tick_agree(monkeypatch, rng, fitted_extended, output, compiled):
    """narx_design (whole drive) and the online tick's regressors (NetworkStack.regressors over the LagBuffer,
    compiled and numpy) compute every term, products, the floored quotient and absolute values included,
    identically."""
    from online_lmn import kernels
    from online_lmn.narx import LagBuffer
    from online_lmn.stack import NetworkStack
    if compiled and not kernels.available():
        pytest.skip("numba is not installed")
    monkeypatch.setenv("ONLINE_LMN_COMPILED", "1" if compiled else "0")
    ident = fitted_extended
    spec = ident.specs_[output]
    assert spec.names == PRESETS["extended"][output].names
    n = 50
    sig = {c: rng.normal(size=n) for c in ("slip_fl", "slip_fr", "steer", "ay", "yaw_rate")}
    sig["vx"] = rng.uniform(-0.5, 30.0, n)  # also below the 1 m/s floor of the divisor
    batch = narx_design(sig, spec, start=2)
    names = ("slip_fl", "slip_fr", "steer", "vx", "ay", "yaw_rate")
    buf = LagBuffer(names, 2)
    stack = NetworkStack(ident.networks_, ident.specs_, buf)
    assert stack.compiled == compiled
    mine = stack.term_net == list(ident.networks_).index(output)
    absolute = np.array([t.absolute for t in spec.terms])
    assert absolute.sum() == 1 and np.array_equal(stack.absolute[mine], absolute)
    for k in range(n):
        values, measured = buf.advanced()
        values[0] = [sig[c][k] for c in names]
        measured[0] = True
        if k >= 2:
            z, _ = stack.regressors(values.ravel(), 0.0)
            np.testing.assert_array_equal(z[mine], (batch[k - 2] - stack.offset[mine]) / stack.scale[mine])
        buf.store(values, measured)
    assert np.all(np.isfinite(batch))
    j = int(np.flatnonzero(absolute)[0])
    signed = narx_design(sig, dataclasses.replace(spec, terms=(dataclasses.replace(spec.terms[j], absolute=False),)),
                         start=2)[:, 0]
    np.testing.assert_array_equal(batch[:, j], np.abs(signed))
    assert (signed < 0).any()


def test_absolute_terms_read_write_and_are_checked():
    from online_lmn.regressors import RegressorSpec, Term, parse_term
    t = parse_term("|vx(k)*yaw_rate(k)|")
    assert t == Term("vx", 0, (("yaw_rate", 0, 1),), True) and str(t) == "|vx(k)*yaw_rate(k)|" and not t.plain
    assert parse_term(" |ay(k)| ") == Term("ay", 0, (), True)
    specs = resolve_regressors({"yaw_rate": {"terms": ["yaw_rate(k-1)", "vx(k-1)", "|ay(k)|"],
                                             "split": ["vx(k-1)", "|ay(k)|"]}})
    assert RegressorSpec.from_dict(specs["yaw_rate"].to_dict()) == specs["yaw_rate"]
    assert specs["yaw_rate"].to_dict()["terms"][-1] == ["ay", 0, [], "abs"]
    with pytest.raises(ConfigurationError, match="may not contain the output itself"):
        resolve_regressors({"yaw_rate": ["yaw_rate(k-1)", "|yaw_rate(k-1)|"]})
    with pytest.raises(ConfigurationError, match="only be 'abs'"):
        RegressorSpec.from_dict({"output": "ay", "terms": [["ay", 1], ["vx", 1, [], "sqrt"]], "split_terms": None})


def test_presets_follow_the_driven_axle():
    from online_lmn.regressors import preset, signals_used
    assert PRESETS["paper"]["ay"].names == preset("paper", "fwd")["ay"].names
    rwd = preset("paper", "rwd")["vx"].names
    assert rwd == ["vx(k-1)", "slip_rr(k-1)", "slip_rr(k-2)", "slip_rl(k-1)", "slip_rl(k-2)", "steer(k-1)"]
    awd = preset("extended", "awd")
    assert {"slip_fl", "slip_fr", "slip_rl", "slip_rr"} <= set(signals_used(awd))
    assert "slip_fl" not in signals_used(preset("extended", "rwd"))
    with pytest.raises(ConfigurationError, match="drive"):
        preset("extended", "4wd")


@pytest.mark.parametrize("drive", ["fwd", "rwd", "awd"])
def test_extended_vx_is_scheduled_on_speed_the_driven_slips_and_the_turn(drive):
    from online_lmn.regressors import DRIVES, preset
    vx = preset("extended", drive)["vx"]
    split = {vx.names[i] for i in vx.split_terms}
    assert split == {"vx(k-1)", "yaw_rate(k-1)", "ay(k-1)"} | {f"{s}(k)" for s in DRIVES[drive]}


def test_lag_buffer_knows_when_its_history_is_all_measured(rng):
    """history_measured (kept as a count by store, the tick's shortcut to its common case) always equals the
    newest max_lag stored rows being all measured: through gaps, a state loaded over it, and a clear."""
    from online_lmn.narx import LagBuffer
    buf = LagBuffer(("a", "b", "c"), 3)
    for k in range(200):
        values, measured = buf.advanced()
        values[0] = rng.normal(size=3)
        measured[0] = rng.random(3) > 0.03  # a gap in about one row in eleven
        buf.store(values, measured, bool(measured[0].all()) if k % 2 else None)
        assert buf.history_measured == bool(buf.measured[:3].all()), k
        if k == 100:  # a loaded state replaces the arrays
            buf.measured = np.ones_like(buf.measured)
            buf.measured[2, 1] = False
            assert not buf.history_measured
            buf.measured[2, 1] = True
            buf.measured = buf.measured.copy()
            assert buf.history_measured
        if k == 150:
            buf.clear()
            assert not buf.history_measured
