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
