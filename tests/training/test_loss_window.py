import math

import torch

from metricrl.training.logging import LossWindow


def _t(**kw):
    return {k: torch.tensor(float(v)) for k, v in kw.items()}


def test_means_per_term_over_the_updates_that_produced_it():
    w = LossWindow()
    w.add(_t(critic=1.0, actor=10.0))
    w.add(_t(critic=3.0))  # an update without an actor step
    w.add(_t(critic=5.0, actor=20.0))
    assert w.count == 3
    m = w.means()
    assert m["critic"] == (1 + 3 + 5) / 3
    assert m["actor"] == (10 + 20) / 2
    assert w.finite()


def test_nonfinite_term_is_named():
    w = LossWindow()
    w.add(_t(a=1.0, b=2.0))
    w.add(_t(a=float("nan"), b=2.0))
    w.add(_t(a=1.0, b=2.0))
    assert not w.finite()
    assert w.nonfinite_terms() == ["a"]
    assert math.isnan(w.means()["a"])


def test_state_round_trip_and_clear():
    w = LossWindow()
    w.add(_t(a=1.5, b=-2.0))
    w.add(_t(a=2.5, b=-4.0))
    v = LossWindow()
    v.load_state_dict(w.state_dict(), "cpu")
    assert v.means() == {"a": 2.0, "b": -3.0} and v.count == 2
    v.add(_t(a=5.0, b=0.0))
    assert v.means() == {"a": 3.0, "b": -2.0}
    v.clear()
    assert v.count == 0 and v.means() == {} and v.finite()
