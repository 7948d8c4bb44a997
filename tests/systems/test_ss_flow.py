"""SS flow system: what is trained, what is frozen, the flow-matching step, validation generation and
init_from with the official SS-flow weights."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from trellis2.models.presets import preset_kwargs
from trellis2.registry import SYSTEMS
from trellis2.systems.flow import FlowInputs
from trellis2.systems.ss_flow import SSFlowSystem

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY_DINO = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
             "num_register_tokens": 4, "patch_size": 16, "image_size": 32}
SAMPLER = {"name": "euler", "steps": 2, "guidance_strength": 7.5, "guidance_rescale": 0.7,
           "guidance_interval": [0.6, 1.0], "rescale_t": 5.0}


def _system(tmp_path=None, resolution=4, **kw):
    """Tiny SS flow on a 16³ occupancy (tiny SS VAE ×4 → 4³ latent), tiny random DINOv3 at 32 px."""
    model = {"name": "ss_flow", **dict(preset_kwargs("ss_flow", "tiny"), resolution=resolution, cond_channels=16,
                                      model_channels=32, num_blocks=1)}
    args = dict(
        timestep_sampler={"name": "logit_normal", "mean": 1.0, "std": 1.0}, p_uncond=0.1, sampler=SAMPLER,
        conditioner={"name": "dinov3", "image_size": 32, "random_init": TINY_DINO},
        ss_vae={"encoder": {"name": "ss_vae_encoder", **preset_kwargs("ss_vae_encoder", "tiny")},
                "decoder": {"name": "ss_vae_decoder", **preset_kwargs("ss_vae_decoder", "tiny")}},
        val_samples=2, log_images=2,
    )
    args.update(kw)
    return SSFlowSystem(model, **args)


def _batch(b=2, grid=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"occupancy": (torch.rand(b, 1, grid, grid, grid, generator=g) > 0.7).float(),
            "image": torch.rand(b, 3, 32, 32, generator=g), "keys": [f"k{i}" for i in range(b)]}


def test_registered_and_only_the_dit_is_trained_saved_and_averaged():
    system = _system()
    assert SYSTEMS.get("ss_flow") is SSFlowSystem
    trainable = {n for n, p in system.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("model.") for n in trainable)
    assert all(k.startswith("model.") for k in system.state_dict())  # frozen parts are not checkpointed
    assert {n for n, _ in system.ema_parameters()} == trainable
    opt = system.configure_optimizers()
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == sum(p.numel() for p in system.model.parameters())
    assert set(system.exportable_modules()) == {"model"}
    system.train()
    assert not any(m.training for m in system.frozen.modules.values())


def test_training_step_gives_dit_gradients_only():
    system = _system()
    loss = system.training_step(_batch(), 0)
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    assert system.model.input_layer.weight.grad is not None
    assert all(p.grad is None for m in system.frozen.modules.values() for p in m.parameters())


def test_flow_loss_matches_the_official_objective():
    """Rebuild one step by hand: logitNormal(1, 1) t, x_t = (1 − t)x0 + (σ + (1 − σ)t)ε, target (1 − σ)ε − x0,
    model called with 1000·t, mean over all elements; p_uncond = 1 gives all-zero conditions."""
    system = _system(p_uncond=1.0)
    calls = {}
    forward = system.model.forward

    def spy(x, t, cond):
        calls["t"], calls["cond"] = t, cond
        return forward(x, t, cond)

    system.model.forward = spy
    x0 = torch.randn(3, 8, 4, 4, 4)
    cond = torch.randn(3, 5, 16)
    terms = system.flow_loss(FlowInputs(x0, cond), torch.Generator().manual_seed(3), train=True)
    loss, per_sample, t = terms["loss"], terms["per_sample"], terms["t"]
    g = torch.Generator().manual_seed(3)
    t_ref = torch.sigmoid(torch.randn(3, generator=g, dtype=torch.float64) + 1.0).float()
    noise = torch.randn(x0.shape, generator=g)
    sigma = 1e-5
    tt = t_ref.view(-1, 1, 1, 1, 1)
    x_t = (1 - tt) * x0 + (sigma + (1 - sigma) * tt) * noise
    with torch.no_grad():
        ref = ((forward(x_t, 1000 * t_ref, torch.zeros_like(cond)) - ((1 - sigma) * noise - x0)) ** 2).mean()
    assert torch.allclose(t, t_ref) and torch.allclose(calls["t"], 1000 * t_ref)
    assert torch.equal(calls["cond"], torch.zeros_like(cond))
    assert torch.allclose(loss, ref, atol=1e-6)
    assert torch.allclose(per_sample.mean(), loss)


def test_validation_generates_logs_iou_and_an_image_for_the_callback(monkeypatch):
    from trellis2.callbacks import ValidationImages

    system = _system()
    logged = {}
    monkeypatch.setattr(system, "log", lambda k, v, **_: logged.__setitem__(k, float(v)))
    system.on_validation_epoch_start()
    batch = _batch()
    system.validation_step(batch, 0)
    assert 0.0 <= logged["val/iou"] <= 1.0 and logged["val/loss"] > 0
    (key, image), = system.validation_images.items()
    assert key == "val/ss_generated" and image.shape == (2 * 16, 6 * 16, 3) and image.dtype.name == "uint8"
    assert image[:, : 3 * 16].max() > 0  # the true occupancy is drawn (left half)

    class Logger:
        def __init__(self):
            self.images = []

        def log_image(self, key, images, step):
            self.images.append((key, images[0].shape, step))

    class Trainer:
        is_global_zero, sanity_checking, global_step = True, False, 7
        loggers = [Logger()]

    ValidationImages().on_validation_epoch_end(Trainer(), system)
    assert Trainer.loggers[0].images == [("val/ss_generated", image.shape, 7)]
    assert system.validation_images == {}
    system.validation_step(batch, 1)  # generation on the first batch only
    assert system.validation_images == {}


def test_missing_inputs_fail_clearly():
    system = _system(conditioner=None, ss_vae=None)
    with pytest.raises(ValueError, match="no ss_vae.encoder"):
        system.latents({"occupancy": torch.zeros(1, 1, 16, 16, 16)})
    with pytest.raises(ValueError, match="no conditioner"):
        system.condition({"image": torch.zeros(1, 3, 32, 32)})
    with pytest.raises(KeyError, match="`ss` latents or an `occupancy`"):
        system.latents({"image": None})
    with pytest.raises(ValueError, match=r"latents of shape \(8, 8, 8, 8\)"):
        system.latents({"ss": torch.zeros(1, 8, 8, 8, 8)})
    with pytest.raises(FileNotFoundError, match="SS VAE decoder weights not found"):
        _system(ss_vae={"decoder": {"name": "ss_vae_decoder", **preset_kwargs("ss_vae_decoder", "tiny")},
                        "decoder_weights": "no/such/file.safetensors"})


def test_frozen_ss_vae_weights_are_loaded(tmp_path):
    from trellis2.models import build

    torch.manual_seed(5)
    dec = build("ss_vae_decoder", "tiny")
    save_file(dec.state_dict(), str(tmp_path / "dec.safetensors"))
    system = _system(ss_vae={"decoder": {"name": "ss_vae_decoder", **preset_kwargs("ss_vae_decoder", "tiny")},
                             "decoder_weights": str(tmp_path / "dec.safetensors")})
    z = torch.randn(1, 8, 4, 4, 4)
    assert torch.equal(system.decode_occupancy(z), dec.eval()(z) > 0)


def test_init_from_accepts_the_official_ss_flow_safetensors(tmp_path, design_dir):
    """The official tiny SS-flow oracle's weights (official key names) as an init_from file: every key loads
    and the system's DiT reproduces the official output."""
    import json

    root = design_dir / "official-forward"
    if not (root / "ss_flow.safetensors").is_file():
        pytest.skip("official ss_flow oracle not available")
    meta = json.loads((root / "ss_flow.json").read_text())
    st = load_file(str(root / "ss_flow.safetensors"))
    official = {k[len("state_dict."):]: v for k, v in st.items() if k.startswith("state_dict.")}
    save_file(official, str(tmp_path / "ss_flow_img_dit.safetensors"))
    a = meta["args"]
    model = {"name": "ss_flow", **{k: a[k] for k in ("resolution", "in_channels", "out_channels", "model_channels",
                                                      "cond_channels", "num_blocks", "num_heads", "mlp_ratio")}}
    system = SSFlowSystem(model, timestep_sampler="uniform", p_uncond=0.1, sampler=SAMPLER)
    report = system.load_initial_weights(tmp_path / "ss_flow_img_dit.safetensors")
    assert report.missing == [] and report.unexpected == [] and report.mismatched == []
    with torch.no_grad():
        out = system.model.eval()(st["input.x"], st["input.t"], st["input.cond"])
    assert torch.allclose(out, st["output"], atol=1e-5)
