"""Background removers (registry :data:`trellis2.registry.BACKGROUND_REMOVERS`): RGB image → RGBA image.

* ``none`` — keeps the image; without an alpha channel the whole image is the object (alpha 255).
* ``rembg`` — the ``rembg`` package (optional; only when importable) with a local ONNX model file: ``model``
  is a path, or a model name looked up as ``<U2NET_HOME or ~/.u2net>/<name>.onnx``. Nothing is downloaded.
* ``birefnet`` — BiRefNet through ``transformers`` (``trust_remote_code``) from a local directory (the
  official pipeline uses ``briaai/RMBG-2.0`` weights, gated, non-commercial licence). The image is downscaled
  so its longest side is at most 1024, the model sees it at 1024², and its sigmoid mask becomes the alpha.

A missing or gated model file raises :class:`ModelFileNotFoundError` naming the file and where to put it.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np
import torch
from PIL import Image

from trellis2.models.conditioners import IMAGENET_MEAN, IMAGENET_STD
from trellis2.registry import BACKGROUND_REMOVERS

__all__ = ["ModelFileNotFoundError", "BackgroundRemover", "NoBackgroundRemoval", "RembgRemover", "BiRefNetRemover",
           "build_background_remover"]


class ModelFileNotFoundError(FileNotFoundError):
    """A model file the pipeline needs is not available locally (the message says where to put it)."""


class BackgroundRemover:
    """Base class: ``remover(image)`` → RGBA :class:`PIL.Image.Image` of the same size."""

    def __call__(self, image: Image.Image) -> Image.Image:
        raise NotImplementedError

    def to(self, device: Union[str, torch.device]) -> "BackgroundRemover":
        """Run on ``device`` (a no-op for removers without a torch model); returns the remover."""
        return self


@BACKGROUND_REMOVERS.register("none")
class NoBackgroundRemoval(BackgroundRemover):
    """Keep the image as it is (an image without alpha becomes fully opaque)."""

    def __call__(self, image: Image.Image) -> Image.Image:
        return image.convert("RGBA")


def _u2net_home() -> Path:
    return Path(os.environ.get("U2NET_HOME", os.path.join(os.path.expanduser("~"), ".u2net")))


@BACKGROUND_REMOVERS.register("rembg")
class RembgRemover(BackgroundRemover):
    """``rembg`` with a local ONNX model (``model``: a path, or a name in ``$U2NET_HOME``)."""

    def __init__(self, model: str = "u2net"):
        if importlib.util.find_spec("rembg") is None:
            raise ImportError("background remover 'rembg' needs the rembg package: pip install rembg")
        import rembg

        path = Path(model).expanduser()
        if not path.suffix:
            path = _u2net_home() / f"{model}.onnx"
        if not path.is_file():
            raise ModelFileNotFoundError(
                f"rembg model file {path} not found; nothing is downloaded: put the ONNX file there (or pass its "
                f"path as `model`; the directory is $U2NET_HOME, default ~/.u2net)")
        name = path.stem if path.parent == _u2net_home() else "u2net_custom"
        kwargs = {} if name != "u2net_custom" else {"model_path": str(path)}
        self.session = rembg.new_session(name, **kwargs)
        self._remove = rembg.remove

    def __call__(self, image: Image.Image) -> Image.Image:
        return self._remove(image.convert("RGB"), session=self.session).convert("RGBA")


@BACKGROUND_REMOVERS.register("birefnet")
class BiRefNetRemover(BackgroundRemover):
    """BiRefNet (``transformers``, remote code of the model directory, local files only)."""

    input_size = 1024
    max_side = 1024

    def __init__(self, model: str = "briaai/RMBG-2.0", device: Union[str, torch.device] = "cpu"):
        import transformers

        path = Path(model).expanduser()
        where = (f"a local directory (config.json, the model's .py files and model.safetensors: a snapshot of the "
                 f"Hugging Face repo {model!r} if it is a repo id; briaai/RMBG-2.0 is gated: accept its licence "
                 f"first) given as `model`, e.g. in the pipeline folder's rembg_model.args.model_name")
        if not (path / "config.json").is_file():
            raise ModelFileNotFoundError(f"BiRefNet background-removal weights {model!r} not found: "
                                         f"{path / 'config.json'} does not exist; nothing is downloaded: put {where}")
        try:
            self.model = transformers.AutoModelForImageSegmentation.from_pretrained(
                str(path), trust_remote_code=True, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise ModelFileNotFoundError(f"BiRefNet weights in {path} could not be loaded ({exc}); put {where}") from exc
        self.model.eval().to(device)
        self.device = torch.device(device)

    def to(self, device: Union[str, torch.device]) -> "BiRefNetRemover":
        self.device = torch.device(device)
        self.model.to(self.device)
        return self

    @torch.no_grad()
    def __call__(self, image: Image.Image) -> Image.Image:
        image = image.convert("RGB")
        scale = min(1.0, self.max_side / max(image.size))
        if scale < 1.0:
            image = image.resize((int(image.width * scale), int(image.height * scale)), Image.Resampling.LANCZOS)
        x = image.resize((self.input_size, self.input_size), Image.Resampling.BILINEAR)
        t = torch.from_numpy(np.asarray(x, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
        t = (t - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        pred = self.model(t.to(self.device))[-1].sigmoid()[0, 0].float().cpu().numpy()
        mask = Image.fromarray((pred * 255).round().astype(np.uint8)).resize(image.size, Image.Resampling.BILINEAR)
        out = image.convert("RGBA")
        out.putalpha(mask)
        return out


def build_background_remover(spec: Optional[Union[str, Mapping[str, Any], BackgroundRemover]]) -> BackgroundRemover:
    """A remover from a name, ``{name, **kwargs}`` or an instance (``None``: ``none``)."""
    if isinstance(spec, BackgroundRemover):
        return spec
    if spec is None:
        return NoBackgroundRemoval()
    if isinstance(spec, str):
        return BACKGROUND_REMOVERS.get(spec)()
    if not isinstance(spec, Mapping) or "name" not in spec:
        raise ValueError(f"a background remover is a name or {{name: ..., ...}} "
                         f"(one of {BACKGROUND_REMOVERS.names()}), got {spec!r}")
    kwargs = {k: v for k, v in spec.items() if k != "name"}
    return BACKGROUND_REMOVERS.get(spec["name"])(**kwargs)
