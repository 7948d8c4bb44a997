from __future__ import annotations

import pytest
import torch

from trellis2.recipes.toy_regression import ToyRegressionSystem
from trellis2.systems.base import build_optimizer, build_scheduler

MODEL = {"name": "toy_mlp", "in_dim": 4, "out_dim": 2, "width": 8, "depth": 1}


def test_optimizer_defaults_to_the_official_adamw_and_names_are_checked():
    params = [torch.nn.Parameter(torch.zeros(2))]
    opt = build_optimizer(params, None)
    assert type(opt) is torch.optim.AdamW
    assert opt.defaults["lr"] == 1e-4 and opt.defaults["weight_decay"] == 0.0
    opt = build_optimizer(params, {"name": "AdamW", "lr": 1e-3, "betas": [0.8, 0.9]})
    assert opt.defaults["betas"] == (0.8, 0.9)
    with pytest.raises(ValueError, match="unknown optimizer .Adamw.; known optimizer names: .*AdamW"):
        build_optimizer(params, {"name": "Adamw"})


def test_schedulers():
    opt = build_optimizer([torch.nn.Parameter(torch.zeros(1))], {"name": "SGD", "lr": 1.0})
    warm = build_scheduler(opt, {"name": "warmup_constant", "warmup_steps": 4})
    assert [warm.lr_lambdas[0](s) for s in (0, 3, 10)] == [0.25, 1.0, 1.0]
    cos = build_scheduler(opt, {"name": "warmup_cosine", "warmup_steps": 2, "total_steps": 12, "min_lr_ratio": 0.1})
    f = cos.lr_lambdas[0]
    assert f(0) == 0.5 and f(2) == pytest.approx(1.0) and f(7) == pytest.approx(0.55) and f(12) == pytest.approx(0.1)
    assert build_scheduler(opt, None) is None
    with pytest.raises(ValueError, match="known"):
        build_scheduler(opt, {"name": "step"})


def test_hyperparameters_include_the_subclass_arguments():
    system = ToyRegressionSystem(model=MODEL, loss="l1", seed=3)
    assert system.hparams["loss"] == "l1" and system.hparams["model"] == MODEL and system.hparams["seed"] == 3


def test_model_config_errors_are_specific():
    with pytest.raises(ValueError, match="'name' key"):
        ToyRegressionSystem(model={"width": 3})
    with pytest.raises(TypeError, match="toy_mlp.*accepted"):
        ToyRegressionSystem(model={**MODEL, "colour": "red"})


def test_checkpoint_lists_exports_and_grad_checkpointing_switch():
    system = ToyRegressionSystem(model={**MODEL, "depth": 2}, grad_checkpointing=True)
    system.setup("fit")
    assert system.model.grad_checkpointing
    checkpoint = {}
    system.on_save_checkpoint(checkpoint)
    assert checkpoint["trellis2"]["exports"] == {"model": {"prefix": "model.", "model": {**MODEL, "depth": 2}}}


def test_step_generator_depends_only_on_seed_step_and_rank():
    a, b = ToyRegressionSystem(model=MODEL, seed=1), ToyRegressionSystem(model=MODEL, seed=1)
    draw = lambda s: torch.rand(3, generator=s.step_generator(torch.device("cpu")))  # noqa: E731
    assert torch.equal(draw(a), draw(b))
    assert not torch.equal(draw(a), draw(ToyRegressionSystem(model=MODEL, seed=2)))


def test_optimizers_and_schedulers_come_from_their_registries():
    from trellis2.registry import LR_SCHEDULERS, OPTIMIZERS

    @OPTIMIZERS.register("test_plain_sgd", override=True)
    class PlainSGD(torch.optim.SGD):
        pass

    @LR_SCHEDULERS.register("test_halved", override=True)
    def halved(optimizer, factor: float = 0.5):
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: factor)

    opt = build_optimizer([torch.nn.Parameter(torch.zeros(1))], {"name": "test_plain_sgd", "lr": 1.0})
    assert type(opt) is PlainSGD
    assert build_scheduler(opt, {"name": "test_halved"}).lr_lambdas[0](7) == 0.5
    with pytest.raises(ValueError, match="test_halved.*unexpected keyword|got an unexpected keyword"):
        build_scheduler(opt, {"name": "test_halved", "warmup_steps": 3})
    assert {"warmup_constant", "warmup_cosine"} <= set(LR_SCHEDULERS.names())
