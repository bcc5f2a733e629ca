import math

import pytest
import torch

from metricrl.metrics import angle, get_distance, huber, list_distances, metric_bound, transition_distance

X = torch.tensor([[1.0, -2.0, 0.5], [0.0, 0.3, 3.0]])
Y = torch.tensor([[0.0, 1.0, 0.5], [0.2, 0.0, 0.0]])


def h(d):  # Huber by hand
    return 0.5 * d * d if abs(d) < 1 else abs(d) - 0.5


def test_psi_by_hand():
    d = [[1.0, -3.0, 0.0], [-0.2, 0.3, 3.0]]
    l1 = [sum(abs(v) for v in r) for r in d]
    l2 = [math.sqrt(sum(v * v for v in r)) for r in d]
    hu = [sum(h(v) for v in r) for r in d]
    exp = {"L1": l1, "L1_mean": [v / 3 for v in l1], "L2": l2, "L2_mean": [v / 3 for v in l2], "huber": hu,
           "huber_mean": [v / 3 for v in hu]}
    for name, want in exp.items():
        torch.testing.assert_close(get_distance("psi", name)(X, Y), torch.tensor(want), msg=name)
    cos = [(-2.0 + 0.25) / (math.sqrt(5.25) * math.sqrt(1.25)), 0.0]
    torch.testing.assert_close(get_distance("psi", "simsr")(X, Y), torch.tensor([1 - c for c in cos]))
    n = [5.25 + 1.25, 9.09 + 0.04]
    th = [math.acos(c) for c in cos]
    mico = get_distance("psi", "mico")
    torch.testing.assert_close(mico(X, Y, beta=0.1), torch.tensor([n[i] + 0.1 * th[i] for i in range(2)]))
    torch.testing.assert_close(mico(X, Y, beta=0.1, half_norm=True),
                               torch.tensor([0.5 * n[i] + 0.1 * th[i] for i in range(2)]))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_mico_angle_at_cos_pm1_finite_value_and_grad(sign):
    x = torch.tensor([[0.3, -1.2, 2.0]], requires_grad=True)
    y = (sign * x.detach() * 2.0).requires_grad_(True)         # cos = +-1 exactly
    d = get_distance("psi", "mico")(x, y, beta=0.5)
    d.sum().backward()
    assert torch.isfinite(d).all() and torch.isfinite(x.grad).all() and torch.isfinite(y.grad).all()
    want_angle = 0.0 if sign > 0 else math.pi
    assert abs(angle(x, y).item() - want_angle) < 1e-3
    # and almost-parallel vectors
    x2 = torch.tensor([[1.0, 1e-6, 0.0]], requires_grad=True)
    y2 = torch.tensor([[1.0, 0.0, 0.0]])
    a = angle(x2, y2)
    a.backward()
    assert torch.isfinite(a).all() and torch.isfinite(x2.grad).all()


def test_reward_distances_by_hand():
    r1, r2 = torch.tensor([0.0, 2.0, 1.0]), torch.tensor([0.5, 0.0, 1.0])
    v1, v2 = torch.tensor([0.1, 0.2, 0.0]), torch.tensor([0.05, 0.3, 0.0])
    torch.testing.assert_close(get_distance("reward", "abs")(r1, r2), torch.tensor([0.5, 2.0, 0.0]))
    torch.testing.assert_close(get_distance("reward", "huber")(r1, r2), torch.tensor([0.125, 1.5, 0.0]))
    torch.testing.assert_close(get_distance("reward", "squared")(r1, r2), torch.tensor([0.25, 4.0, 0.0]))
    rap = torch.tensor([0.25 - 0.15, 4.0 - 0.5, 0.0])
    torch.testing.assert_close(get_distance("reward", "rap")(r1, r2, var1=v1, var2=v2), rap)
    torch.testing.assert_close(get_distance("reward", "rap_sqrt")(r1, r2, var1=v1, var2=v2),
                               torch.sqrt(torch.relu(rap)))
    with pytest.raises(ValueError, match="variances"):
        get_distance("reward", "rap")(r1, r2)


def test_transition_distances_by_hand_and_clamp():
    mu1, mu2 = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 2.0]])
    s1, s2 = torch.tensor([[0.5, 1.0]]), torch.tensor([[0.5, 3.0]])
    # dims: dmu = (1, -2), ds = (0, -2)
    want = {
        "L2_mean": (math.sqrt(1 + 0) + math.sqrt(4 + 4)) / 2,
        "huber_mean": (0.5 + 1.5) / 2 + (0 + 1.5) / 2,
        "huber": (0.5 + 1.5) + (0 + 1.5),
        "L2": math.sqrt(5 + 4),
        "L1": math.sqrt(3 ** 2 + 2 ** 2),
        "L2_mean_nostd": (1 + 2) / 2,
        "zero": 0.0,
    }
    for name, w in want.items():
        got = transition_distance(name, mu1, mu2, s1, s2, bound=1e9)
        torch.testing.assert_close(got, torch.tensor([w]), msg=name)
    # the clamp to [0, C]
    assert transition_distance("huber", mu1, mu2, s1, s2, bound=2.0).item() == 2.0
    assert metric_bound(1.0, 0.99, 0.0, 4.0) == pytest.approx(400.0)
    big = torch.full((1, 2), 1e4)
    assert transition_distance("L2", big, -big, s1, s2, bound=metric_bound(1.0, 0.99, 0.0, 2.0)).item() == \
        pytest.approx(200.0)


def test_unknown_names_list_valid_ones():
    with pytest.raises(ValueError, match="valid psi distances.*huber_mean"):
        get_distance("psi", "nope")
    assert "mico" in list_distances("psi") and "L2_mean" in list_distances("transition")
    torch.testing.assert_close(huber(torch.tensor([0.5, -2.0])), torch.tensor([0.125, 1.5]))
