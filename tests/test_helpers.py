"""The exact fallback of the soundness assertions: `exact_forward` is the real-valued network,
and `assert_sound` lets exact values overrule float64 only where float64 rounded."""

from __future__ import annotations

import pytest
import torch
from helpers import assert_sound, exact_forward
from torch import nn

from certgym.bounds import DTYPE
from certgym.policy import Affine


def test_exact_forward_is_the_float64_network_to_rounding():
    torch.manual_seed(0)
    mlp = nn.Sequential(
        nn.Flatten(),
        Affine(2.0, 0.5, -0.25),
        nn.Linear(6, 5),
        nn.Tanh(),
        nn.Linear(5, 4),
        nn.LeakyReLU(0.1),
        nn.Linear(4, 3),
        nn.Sigmoid(),
        nn.Linear(3, 2),
        nn.ReLU(),
    )
    cnn = nn.Sequential(
        nn.Conv2d(2, 3, 3, stride=2, padding=1), nn.ReLU(), nn.Flatten(), nn.Linear(12, 2)
    )
    for net, shape in ((mlp, (6,)), (cnn, (2, 4, 4))):
        x = torch.randn(shape, dtype=DTYPE)
        want = net.double()(x[None])[0]
        got = torch.tensor([float(v) for v in exact_forward(net, x)], dtype=DTYPE)
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-14), (got, want)


def test_exact_values_decide_only_where_float64_rounded():
    # 1 + 2^-53 + 2^-53 summed left to right in float64 is 1 (the first sum ties to even);
    # the exact value is 1 + 2^-52, which the lower bound equals
    lin = nn.Linear(3, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    x = torch.tensor([1.0, 2.0**-53, 2.0**-53], dtype=DTYPE)
    y = torch.tensor([(1.0 + 2.0**-53) + 2.0**-53], dtype=DTYPE)
    assert float(y) == 1.0
    lower = 1.0 + 2.0**-52

    def exact(lo):
        return lambda idx: (exact_forward(lin, x)[idx[0]], lo, 2.0)

    assert_sound(y, torch.tensor([lower], dtype=DTYPE), torch.tensor([2.0]), exact(lower))
    with pytest.raises(AssertionError, match="not in"):  # a real escape, by one ulp
        up = 1.0 + 2.0**-51
        assert_sound(y, torch.tensor([up], dtype=DTYPE), torch.tensor([2.0]), exact(up))
