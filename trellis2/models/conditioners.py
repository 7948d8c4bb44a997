"""Image conditioners: frozen ViT feature extractors whose tokens are the flows' cross-attention context.

Registered in :data:`trellis2.registry.IMAGE_CONDITIONERS`:

* ``dinov3`` — the official TRELLIS.2 extractor: DINOv3 ViT-L/16 (``facebook/dinov3-vitl16-pretrain-lvd1689m``)
  at 512 px. Embeddings, RoPE and **all** transformer layers run; the model's own final norm is skipped and a
  parameter-free layer norm is applied to the output instead. Every token is kept: CLS + 4 registers +
  (S/16)² patches = **1029** tokens of width 1024 at 512 px (4101 at 1024 px).
* ``dinov2`` — TRELLIS v1's extractor: DINOv2 ViT-L/14 with registers (``facebook/dinov2-with-registers-large``)
  at 518 px, pre-norm tokens plus a parameter-free layer norm, every token kept (1 + 4 + 37² = 1374).

Input: RGB in [0, 1], shape (B, 3, S, S) — already the training crop (:mod:`trellis2.data.views`), which is
premultiplied by alpha (black background). The conditioner normalises with the ImageNet mean/std. Tensors are
used at their own size, as the official extractor does; :meth:`ImageConditioner.prepare_images` turns PIL
images / uint8 arrays into such a tensor with the official LANCZOS resize to ``image_size``.

Weights are loaded with ``transformers`` from a local directory (``save_pretrained`` or a downloaded snapshot)
or from the Hugging Face cache, always with ``local_files_only=True``: nothing is ever downloaded. A missing or
gated model raises :class:`ConditionerWeightsNotFoundError` naming the model id, the directory that was
looked at and the cache path where a snapshot would be found.

The backbone is frozen and always kept in eval mode (DINOv3's RoPE applies random shift/jitter/rescale
augmentations in train mode); gradients never flow into it.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
import transformers
from PIL import Image
from torch import nn

from trellis2.registry import IMAGE_CONDITIONERS

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ConditionerWeightsNotFoundError",
    "ImageConditioner",
    "DinoV3Conditioner",
    "DinoV2Conditioner",
    "build_conditioner",
    "hf_cache_dir",
]

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

ImageInput = Union[torch.Tensor, Image.Image, np.ndarray, Sequence[Union[Image.Image, np.ndarray]]]


class ConditionerWeightsNotFoundError(FileNotFoundError):
    """The conditioner's weights are not available locally (missing directory, not in the HF cache, or a
    gated model whose files were never downloaded)."""


def hf_cache_dir(cache_dir: Optional[Union[str, Path]] = None) -> Path:
    """The Hugging Face hub cache that ``from_pretrained`` reads (``cache_dir``, else ``$HF_HUB_CACHE``,
    else ``$HF_HOME/hub``, else ``~/.cache/huggingface/hub``)."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "huggingface")
    return Path(home).expanduser() / "hub"


def _looks_like_repo_id(name: str) -> bool:
    parts = name.split("/")
    return len(parts) == 2 and all(parts) and not name.startswith((".", "~")) and "\\" not in name


def _missing_message(kind: str, name: str, default_id: str, cache: Path, reason: str) -> str:
    repo = name if _looks_like_repo_id(name) else default_id
    snapshot = cache / ("models--" + repo.replace("/", "--"))
    return (
        f"{kind} weights {name!r} are not available locally ({reason}). Nothing is downloaded: either put a "
        f"model directory (config.json + model.safetensors, e.g. from save_pretrained or a snapshot of the Hugging "
        f"Face repo {repo!r}) somewhere and pass its path as `model`, or place the snapshot in the Hugging Face "
        f"cache at {snapshot} (for example `hf download {repo}` on a machine with access; the model is gated: "
        f"accept its licence on huggingface.co/{repo} first)."
    )


class ImageConditioner(nn.Module):
    """A frozen Hugging Face ViT producing layer-normed tokens of every position (see the module docstring).

    Args:
        model: a local model directory, or a Hugging Face repo id looked up in the local cache only.
        image_size: side of the images :meth:`prepare_images` makes (tensors are taken at their own size).
        cache_dir: the Hugging Face cache to read (default: the standard cache).
        dtype: parameter dtype of the backbone (``"float32"``, ``"bfloat16"``, ``"float16"``).
        random_init: instead of loading weights, a randomly initialised backbone (seed 0) of this
            ``transformers`` config (e.g. ``{hidden_size: 32, num_hidden_layers: 2, ...}``): CPU smoke runs and
            tests only — its tokens carry no image semantics. ``model`` must then be unset.
    """

    @staticmethod
    def backbone_classes() -> tuple[type, type]:
        """``(transformers model class, its config class)``; looked up on use, since touching a
        ``transformers`` model class imports its modelling code (seconds), which a process that only
        composes a pipeline (the demo's start-up) does not need."""
        raise NotImplementedError  # pragma: no cover - per backbone
    default_model: str = ""
    kind: str = "conditioner"
    final_norm: str = "norm"  # the backbone's output norm, replaced by a parameter-free layer norm

    def __init__(self, model: Optional[str] = None, image_size: int = 512, cache_dir: Optional[str] = None,
                 dtype: str = "float32", random_init: Optional[Mapping[str, Any]] = None):
        super().__init__()
        self.image_size = int(image_size)
        if random_init is not None:
            if model is not None:
                raise ValueError(f"{self.kind}: give either model (weights) or random_init (a config), not both")
            self.source = "random_init"
            log.warning("%s conditioner: randomly initialised backbone (random_init); its tokens carry no image "
                        "semantics", self.kind)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                model_class, config_class = self.backbone_classes()
                backbone = model_class(config_class(**dict(random_init))).to(_dtype(dtype))
        else:
            self.source = str(model or self.default_model)
            backbone = self._load(self.source, cache_dir, _dtype(dtype))
        if not isinstance(getattr(backbone, self.final_norm, None), nn.LayerNorm):
            raise TypeError(f"{self.kind}: {self.source!r} loaded as {type(backbone).__name__} without a final "
                            f"LayerNorm {self.final_norm!r}; is it a {self.backbone_classes()[0].__name__} checkpoint?")
        setattr(backbone, self.final_norm, nn.Identity())  # the official: final norm skipped
        backbone.requires_grad_(False)
        self.backbone = backbone.eval()
        cfg = backbone.config
        self.patch_size = int(cfg.patch_size)
        self.channels = int(cfg.hidden_size)
        self.num_prefix_tokens = 1 + int(getattr(cfg, "num_register_tokens", 0))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # -- loading ---------------------------------------------------------------------------------------
    def _load(self, name: str, cache_dir: Optional[str], dtype: torch.dtype) -> nn.Module:
        path = Path(name).expanduser()
        cache = hf_cache_dir(cache_dir)
        if path.is_dir():
            if not (path / "config.json").is_file():
                raise ConditionerWeightsNotFoundError(
                    _missing_message(self.kind, name, self.default_model, cache, f"{path} has no config.json"))
            target, kwargs = str(path), {}
        elif _looks_like_repo_id(name) and not path.exists():
            target, kwargs = name, {"cache_dir": str(cache)}
        else:
            raise ConditionerWeightsNotFoundError(
                _missing_message(self.kind, name, self.default_model, cache, f"no directory {path}"))
        try:
            return self.backbone_classes()[0].from_pretrained(target, local_files_only=True, dtype=dtype, **kwargs)
        except (OSError, ValueError) as exc:  # transformers reports a missing/gated snapshot as OSError
            raise ConditionerWeightsNotFoundError(
                _missing_message(self.kind, name, self.default_model, cache, f"{type(exc).__name__}: {exc}")
            ) from exc

    def train(self, mode: bool = True) -> "ImageConditioner":
        super().train(mode)
        self.backbone.eval()  # frozen; DINOv3 RoPE would augment positions in train mode
        return self

    # -- inputs ----------------------------------------------------------------------------------------
    def num_tokens(self, size: Optional[int] = None) -> int:
        """Tokens of an image of side ``size`` (default ``image_size``): prefix tokens + patches."""
        side = (size or self.image_size) // self.patch_size
        return self.num_prefix_tokens + side * side

    def prepare_images(self, images: ImageInput) -> torch.Tensor:
        """PIL images / uint8 (H, W, 3|4) arrays → float (B, 3, S, S) RGB in [0, 1], LANCZOS-resized to
        ``image_size`` (the official). Alpha is dropped: premultiply first (:func:`trellis2.render.crop.crop_view`)."""
        if isinstance(images, (Image.Image, np.ndarray)):
            images = [images]
        out = []
        for img in images:
            if isinstance(img, np.ndarray):
                img = Image.fromarray(np.asarray(img, dtype=np.uint8))
            if not isinstance(img, Image.Image):
                raise TypeError(f"{self.kind}: expected PIL images or uint8 arrays, got {type(img).__name__}")
            img = img.convert("RGB").resize((self.image_size, self.image_size), Image.Resampling.LANCZOS)
            out.append(torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1))
        return torch.stack(out).to(self.mean.device)

    # -- forward ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, images: ImageInput) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] (or PIL / arrays, see :meth:`prepare_images`) → (B, N, C) tokens,
        each layer-normed without affine parameters."""
        x = images if isinstance(images, torch.Tensor) else self.prepare_images(images)
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"{self.kind}: images must be (B, 3, H, W) RGB, got {tuple(x.shape)}")
        if x.shape[-1] % self.patch_size or x.shape[-2] % self.patch_size:
            raise ValueError(f"{self.kind}: image size {tuple(x.shape[-2:])} is not a multiple of the patch size "
                             f"{self.patch_size}")
        x = (x.to(self.mean.dtype) - self.mean) / self.std
        hidden = self.backbone(pixel_values=x).last_hidden_state  # final norm replaced by Identity
        return F.layer_norm(hidden, hidden.shape[-1:])


@IMAGE_CONDITIONERS.register("dinov3")
class DinoV3Conditioner(ImageConditioner):
    """DINOv3 ViT-L/16 (TRELLIS.2): 1029 tokens × 1024 at 512 px."""

    @staticmethod
    def backbone_classes() -> tuple[type, type]:
        return transformers.DINOv3ViTModel, transformers.DINOv3ViTConfig

    default_model = "facebook/dinov3-vitl16-pretrain-lvd1689m"
    kind = "DINOv3"
    final_norm = "norm"

    def __init__(self, model: Optional[str] = None, image_size: int = 512, cache_dir: Optional[str] = None,
                 dtype: str = "float32", random_init: Optional[Mapping[str, Any]] = None):
        super().__init__(model, image_size, cache_dir, dtype, random_init)


@IMAGE_CONDITIONERS.register("dinov2")
class DinoV2Conditioner(ImageConditioner):
    """DINOv2 ViT-L/14 with registers (TRELLIS v1): 1374 tokens × 1024 at 518 px."""

    @staticmethod
    def backbone_classes() -> tuple[type, type]:
        return transformers.Dinov2WithRegistersModel, transformers.Dinov2WithRegistersConfig

    default_model = "facebook/dinov2-with-registers-large"
    kind = "DINOv2"
    final_norm = "layernorm"

    def __init__(self, model: Optional[str] = None, image_size: int = 518, cache_dir: Optional[str] = None,
                 dtype: str = "float32", random_init: Optional[Mapping[str, Any]] = None):
        super().__init__(model, image_size, cache_dir, dtype, random_init)


def _dtype(name: str) -> torch.dtype:
    table = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
    if name not in table:
        raise ValueError(f"conditioner dtype must be one of {sorted(table)}, got {name!r}")
    return table[name]


def build_conditioner(spec: Any) -> ImageConditioner:
    """``{name: dinov3 | dinov2, model: <dir or repo id>, image_size, ...}`` → the registered conditioner."""
    if isinstance(spec, ImageConditioner):
        return spec
    if not isinstance(spec, Mapping) or "name" not in spec:
        raise ValueError(f"a conditioner config needs a 'name' (one of {IMAGE_CONDITIONERS.names()}), got {spec!r}")
    kwargs = {k: v for k, v in spec.items() if k != "name"}
    return IMAGE_CONDITIONERS.get(spec["name"])(**kwargs)
