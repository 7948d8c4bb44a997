from __future__ import annotations

import pytest
import torch

from trellis2.recipes.toy_mlp import ToyMLP
from trellis2.registry import MODELS


def test_gradient_checkpointing_gives_the_same_gradients():
    torch.manual_seed(0)
    model = MODELS.get("toy_mlp")(in_dim=4, out_dim=2, width=8, depth=3)
    x = torch.randn(5, 4)
    model(x).square().sum().backward()
    plain = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    model.set_grad_checkpointing(True)
    model(x).square().sum().backward()
    for a, p in zip(plain, model.parameters()):
        torch.testing.assert_close(p.grad, a)


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="bad sizes"):
        ToyMLP(in_dim=0, out_dim=2)
