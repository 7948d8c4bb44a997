"""Image losses for render supervision: SSIM and LPIPS (VGG), both differentiable.

SSIM follows the official SC-VAE: 11×11 Gaussian window with σ 1.5, ``C1 = 0.01²``, ``C2 = 0.03²``, zero
padding, mean over all pixels and channels (images in [0, 1]).

LPIPS uses the ``lpips`` package (VGG16 trunk, v0.1 linear heads shipped inside the package). The VGG16
trunk weights are ImageNet weights that the package would normally download through torchvision; here
they are only ever read from disk, never fetched:

* ``load_lpips(backbone_path=...)``: a torchvision ``vgg16`` state dict (``features.N.weight`` keys), a
  state dict of the whole LPIPS module (``net.sliceK.N.weight`` keys), or a directory holding
  ``vgg16-397923af.pth``;
* otherwise the environment variable ``TRELLIS2_LPIPS_VGG`` (same meaning);
* otherwise torch hub's checkpoint cache (``$TORCH_HOME/hub/checkpoints/vgg16-397923af.pth``), where
  torchvision stores it.

When none exists a :class:`FileNotFoundError` says where to put the file. ``pretrained=False`` builds
a randomly initialised trunk (for tests and smoke runs only: its distances mean nothing perceptually).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ssim", "gaussian_window", "load_lpips", "lpips_loss", "lpips_weight_paths", "LPIPSWeightsMissing",
           "VGG16_FILENAME"]

VGG16_FILENAME = "vgg16-397923af.pth"
LPIPS_VGG_ENV = "TRELLIS2_LPIPS_VGG"


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float32, device=None) -> Tensor:
    """Normalised (size, size) Gaussian window."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    g = torch.exp(-(x * x) / (2.0 * sigma * sigma))
    g = g / g.sum()
    return torch.outer(g, g).to(dtype=dtype, device=device)


def ssim(x: Tensor, y: Tensor, *, window_size: int = 11, sigma: float = 1.5, reduction: str = "mean") -> Tensor:
    """Structural similarity of images (B, C, H, W) in [0, 1]; ``reduction`` "mean" or "none" (SSIM map).

    The Gaussian window is applied as two 1-D passes (it is separable; with zero padding the result is
    the 2-D window's), to all five local moments in one convolution per pass.
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ssim expects two (B, C, H, W) tensors of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    b, c, h, w = x.shape
    g = gaussian_window(window_size, sigma, dtype=torch.float64)
    g1 = (g.sum(1) / g.sum()).to(dtype=x.dtype, device=x.device)  # the 1-D factor of the window
    pad = window_size // 2
    moments = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5C, H, W)
    k = 5 * c
    out = F.conv2d(moments, g1.view(1, 1, -1, 1).expand(k, 1, -1, 1), padding=(pad, 0), groups=k)
    out = F.conv2d(out, g1.view(1, 1, 1, -1).expand(k, 1, 1, -1), padding=(0, pad), groups=k)
    mu_x, mu_y, exx, eyy, exy = out.split(c, dim=1)
    sxx = exx - mu_x * mu_x
    syy = eyy - mu_y * mu_y
    sxy = exy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    m = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (sxx + syy + c2))
    if reduction == "mean":
        return m.mean()
    if reduction == "none":
        return m
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


class LPIPSWeightsMissing(FileNotFoundError):
    """The VGG16 trunk weights for LPIPS are not on disk."""


def lpips_weight_paths(backbone_path: str | os.PathLike | None = None) -> list[Path]:
    """Where :func:`load_lpips` looks for the VGG16 trunk weights, in order: ``backbone_path`` (a file, or a
    folder holding it), the folder or file of ``$TRELLIS2_LPIPS_VGG``, torch hub's checkpoint folder."""
    paths = []
    for p in (backbone_path, os.environ.get(LPIPS_VGG_ENV)):
        if p:
            p = Path(p).expanduser()
            paths.append(p / VGG16_FILENAME if p.is_dir() else p)
    paths.append(Path(torch.hub.get_dir()) / "checkpoints" / VGG16_FILENAME)
    return paths


def _map_vgg_state(state: dict, module: nn.Module) -> dict:
    """Map a torchvision vgg16 state dict (``features.N.*``) onto lpips' sliced trunk (``net.sliceK.N.*``)."""
    if any(k.startswith("net.slice") for k in state):
        return {k: v for k, v in state.items() if k.startswith("net.")}
    owner = {}
    for name, _ in module.net.named_parameters():
        slice_name, idx, kind = name.split(".")  # sliceK.N.weight
        owner[f"features.{idx}.{kind}"] = f"net.{slice_name}.{idx}.{kind}"
    mapped = {owner[k]: v for k, v in state.items() if k in owner}
    missing = sorted(set(owner) - set(state))
    if missing:
        raise ValueError(f"VGG16 state dict lacks {len(missing)} trunk tensors, e.g. {missing[:3]}")
    return mapped


def load_lpips(
    pretrained: bool = True,
    *,
    backbone_path: str | os.PathLike | None = None,
    device: torch.device | str | None = None,
) -> nn.Module:
    """An ``lpips.LPIPS(net="vgg")`` module in eval mode with frozen parameters; never downloads anything.

    ``pretrained=True`` loads the VGG16 trunk from disk (see the module docstring) and raises
    :class:`LPIPSWeightsMissing` naming the paths it tried when the file is absent. ``pretrained=False``
    keeps a random trunk (tests only). The linear heads always come from the ``lpips`` package itself.
    """
    try:
        import lpips
    except ImportError as exc:  # pragma: no cover - lpips is a declared dependency
        raise ImportError("LPIPS needs the 'lpips' package: pip install lpips") from exc
    state = None
    if pretrained:
        tried = lpips_weight_paths(backbone_path)
        found = next((p for p in tried if p.is_file()), None)
        if found is None:
            raise LPIPSWeightsMissing(
                "LPIPS VGG16 trunk weights not found; tried: " + ", ".join(str(p) for p in tried)
                + f". Place torchvision's {VGG16_FILENAME} in one of these (or pass backbone_path=, or set "
                f"{LPIPS_VGG_ENV}); use load_lpips(pretrained=False) only for tests (random trunk)."
            )
        state = torch.load(found, map_location="cpu", weights_only=True)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torchvision's deprecation notice for pretrained=False
        # pnet_rand=True: lpips builds the trunk without weights, so torchvision never tries to download
        model = lpips.LPIPS(net="vgg", pretrained=True, pnet_rand=True, verbose=False)
    if state is not None:
        missing, unexpected = model.load_state_dict(_map_vgg_state(state, model), strict=False)
        trunk_missing = [k for k in missing if k.startswith("net.")]
        if trunk_missing:
            raise ValueError(f"VGG16 weights do not cover the LPIPS trunk: missing {trunk_missing[:3]} ...")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model.to(device) if device is not None else model


def lpips_loss(model: nn.Module, x: Tensor, y: Tensor) -> Tensor:
    """Batch-mean LPIPS distance of images (B, 3, H, W) in [0, 1] (mapped to [−1, 1] as the official)."""
    if x.shape != y.shape or x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"lpips_loss expects two (B, 3, H, W) tensors of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    return model(x * 2 - 1, y * 2 - 1).mean()
