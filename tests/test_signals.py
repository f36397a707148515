"""Signal names: defaults, checks against the problem's sizes, lookup, units, table columns."""

import pytest

from ctpg.model.signals import SignalError, SignalNames, Surface, Tracking, column_names, describe

SIZES = dict(x=2, xc=1, y=2, r=1, u=1, K=3, inputs=2)


def test_defaults_fill_every_group():
    n = SignalNames().resolved(SIZES)
    assert n.x == ("x[0]", "x[1]") and n.K == ("K[0]", "K[1]", "K[2]") and n.inputs == ("inputs[0]", "inputs[1]")


def test_lookup_units_and_scales():
    n = SignalNames(x=("theta", "omega"), y=("theta", "omega"), r=("ref",), units={"theta": "deg"},
                    scales={"theta": 57.0}).resolved(SIZES)
    assert n.find("theta") == ("x", 0) and n.find("ref") == ("r", 0) and n.find("K[2]") == ("K", 2)
    assert n.label("theta") == "theta [deg]" and n.label("omega") == "omega"
    assert n.scale("theta") == 57.0 and n.scale("omega") == 1.0
    with pytest.raises(SignalError, match="unknown signal 'phi'; known: theta, omega"):
        n.find("phi")


def test_bad_names_are_refused():
    with pytest.raises(SignalError, match=r"SignalNames.x: 3 names for 2 components \(a, b, c\)"):
        SignalNames(x=("a", "b", "c")).resolved(SIZES)
    with pytest.raises(SignalError, match=r"SignalNames.K: duplicate names \['k'\]"):
        SignalNames(K=("k", "k", "j")).resolved(SIZES)
    with pytest.raises(SignalError, match="unknown signal 'pos'"):
        SignalNames(tracking=(Tracking("pos", "x[0]"),)).resolved(SIZES)
    with pytest.raises(SignalError, match="SignalNames.surface: 'h' is not a policy input"):
        SignalNames(surface=Surface(("inputs[0]", "h"))).resolved(SIZES)


def test_columns_prefix_a_name_used_twice():
    n = SignalNames(x=("theta", "omega"), y=("theta", "rate")).resolved(SIZES)
    cols = column_names(n)
    assert [c for c, _, _ in cols][:6] == ["theta", "omega", "xc[0]", "y.theta", "rate", "r[0]"]
    assert cols[3] == ("y.theta", "y", 0) and len(cols) == 2 + 1 + 2 + 1 + 1 + 3
    d = describe(n)
    assert d["y"] == ["theta", "rate"] and d["tracking"] == [] and d["colour_by"] is None
