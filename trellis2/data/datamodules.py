"""Lightning DataModules over prepared shards: ``ovoxel`` (SC-VAE training) and ``latent`` (flows).

Both stream webdataset shards through :class:`~trellis2.data.stream.ShardStream`: voxel/token-budget
batches, filters from the manifest, shards split over ranks and workers with equal batch counts per rank,
corrupt samples skipped and counted, several datasets mixed by weight. Each batch is a dict; besides
the model inputs it carries ``keys``, ``num_skipped``/``num_shard_errors`` (since the worker's previous
batch) and ``is_padding`` (eval padding batches, which systems should leave out of metrics).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
import torch
from lightning.pytorch import LightningDataModule

from trellis2 import sparse as sp
from trellis2.ovoxel.storage import from_bytes, quantize_dual_vertices

from ..registry import DATAMODULES
from . import format as fmt
from .filters import SampleFilter, voxel_count_key
from .shards import list_shards, read_manifest
from .stream import EpochLoader, ShardSource, ShardStream
from .views import ViewSampler
from .prepare import PrepareConfig, finished, prepare_whole
from .synthetic import write_synthetic_assets

__all__ = [
    "DatasetSpec",
    "ShardDataModule",
    "OVoxelDataModule",
    "OVoxelDecoder",
    "collate_ovoxel",
    "LatentDecoder",
    "collate_latent",
    "MATERIAL_ATTRS",
    "SparseParts",
    "materialize",
]

log = logging.getLogger(__name__)

# the official material layout: base_color (3), metallic, roughness, alpha → 6 channels
MATERIAL_ATTRS = (("base_color", 3), ("metallic", 1), ("roughness", 1), ("alpha", 1))


@dataclass
class DatasetSpec:
    """One prepared dataset folder and its weight in the mixture."""

    path: str
    weight: float = 1.0
    name: Optional[str] = None


def _specs(path: Optional[str], datasets: Optional[Sequence[Any]]) -> list[DatasetSpec]:
    if (path is None) == (not datasets):
        raise ValueError("give exactly one of path (a prepared dataset folder) or datasets "
                         "([{path, weight}, ...])")
    if path is not None:
        return [DatasetSpec(str(path))]
    out = []
    for d in datasets:
        if isinstance(d, (str, Path)):
            out.append(DatasetSpec(str(d)))
        else:
            d = dict(d)
            unknown = set(d) - {"path", "weight", "name"}
            if unknown or "path" not in d:
                raise ValueError(f"dataset entries take path, weight, name; got {sorted(d)}")
            out.append(DatasetSpec(str(d["path"]), float(d.get("weight", 1.0)), d.get("name")))
    return out


# feature encodings of SparseParts in transit, expanded by materialize (on the device after transfer)
_TRANSFORMS = ("none", "ovoxel_shape", "signed_u8")


@dataclass
class SparseParts:
    """A batched sparse tensor in transit, in compact form.

    ``feats`` (N, C) in the encoding ``transform`` names: ``"none"`` (as is), ``"ovoxel_shape"`` (uint8
    (N, 4): three uint8 dual-vertex coordinates and the 3 flags as bits, expanded to float (N, 6)
    ``[dv, flags]``), ``"signed_u8"`` (uint8 → ``u8 / 255 · 2 − 1`` float). ``coords`` (N, 3) int16
    voxel coordinates and ``counts`` (B,) voxels per sample (rows of a sample contiguous), or ``share``:
    the name of the batch entry whose coordinates these features sit on.

    DataLoader workers send these (10 bytes per voxel for an O-Voxel shape instead of 40, and a
    ``SparseTensor``'s structure with its memo is better built where it is used); :func:`materialize`
    turns them into ``SparseTensor`` s, on whatever device the parts were moved to.
    """

    feats: torch.Tensor
    coords: Optional[torch.Tensor] = None
    counts: Optional[torch.Tensor] = None
    share: Optional[str] = None
    transform: str = "none"

    def __post_init__(self) -> None:
        if self.transform not in _TRANSFORMS:
            raise ValueError(f"unknown SparseParts transform {self.transform!r}; known: {_TRANSFORMS}")
        if (self.share is None) == (self.coords is None):
            raise ValueError("SparseParts needs exactly one of coords (with counts) or share")

    def pin_memory(self) -> "SparseParts":
        pin = lambda t: None if t is None else t.pin_memory()  # noqa: E731
        return SparseParts(pin(self.feats), pin(self.coords), pin(self.counts), self.share, self.transform)

    def expanded_feats(self) -> torch.Tensor:
        f = self.feats
        if self.transform == "ovoxel_shape":
            bits = f[:, 3:4]
            out = torch.cat([f[:, :3], bits & 1, (bits >> 1) & 1, bits >> 2], dim=1).to(torch.float32)
            out[:, :3].div_(255.0)  # a true division: bit-identical to the storage's u8 / 255
            return out
        if self.transform == "signed_u8":
            out = f.to(torch.float32)
            out /= 255.0
            return out.mul_(2.0).sub_(1.0)
        return f

    def full_coords(self) -> torch.Tensor:
        """(N, 4) int32 ``(b, x, y, z)``."""
        counts = self.counts.to(device=self.coords.device, dtype=torch.int64)
        b = torch.repeat_interleave(torch.arange(counts.numel(), device=self.coords.device, dtype=torch.int32),
                                    counts)
        return torch.cat([b[:, None], self.coords.to(torch.int32)], dim=1)


def _sparse_parts(feats: list[torch.Tensor], coords: list[torch.Tensor], transform: str = "none") -> SparseParts:
    return SparseParts(torch.cat(feats, 0), torch.cat([c.to(torch.int16) for c in coords], 0),
                       torch.tensor([len(c) for c in coords], dtype=torch.int64), transform=transform)


def materialize(batch: Any) -> Any:
    """Replace the :class:`SparseParts` entries of a batch dict by ``SparseTensor`` s (entries with
    ``share`` reuse the structure of the entry they name). Idempotent."""
    if not isinstance(batch, dict):
        return batch
    parts = {k: v for k, v in batch.items() if isinstance(v, SparseParts)}
    if not parts:
        return batch
    out = dict(batch)
    for k, v in parts.items():
        if v.share is None:
            out[k] = sp.SparseTensor(v.expanded_feats(), v.full_coords(), batch_size=int(v.counts.numel()))
    for k, v in parts.items():
        if v.share is not None:
            out[k] = out[v.share].replace(v.expanded_feats())
    return out


# --------------------------------------------------------------------------------------------------
# O-Voxel samples


def shape_sample(key: str, ov, quantize: Callable) -> dict:
    """The shape part of a decoded sample: ``{key, coords (N, 3) int16, shape_u8 (N, 4) uint8}`` with the
    stored uint8 dual vertices (``quantize``, exact on decoded values) and the flags as bits x|y<<1|z<<2."""
    flags = ov.flags.to(torch.uint8)
    bits = flags[:, 0] | (flags[:, 1] << 1) | (flags[:, 2] << 2)
    shape = torch.cat([quantize(ov.dual_vertices), bits[:, None]], dim=1)
    return {"key": key, "coords": ov.coords.to(torch.int16), "shape_u8": shape}


def sample_ovoxel(raw: Mapping[str, Any], resolution: int):
    """The sample's O-Voxel at ``resolution`` (a :class:`~trellis2.ovoxel.OVoxel`), or a named error."""
    name = fmt.ovoxel_field(resolution)
    if name not in raw:
        raise KeyError(f"sample has no {name} (members: {sorted(k for k in raw if not k.startswith('__'))})")
    ov = from_bytes(raw[name])
    if ov.resolution != resolution:
        raise ValueError(f"{name} holds resolution {ov.resolution}")
    return ov


class OVoxelDecoder:
    """Raw sample → ``{key, coords, shape_u8, material_u8?, mesh?}`` (picklable, for DataLoader workers).

    ``coords`` (N, 3) int16; ``shape_u8`` (N, 4) uint8: the stored uint8 dual vertices (3) and the
    flags as bits x|y<<1|z<<2; ``material_u8`` (N, 6) uint8 in the official layout base_color, metallic,
    roughness, alpha. :func:`collate_ovoxel` and :func:`materialize` expand them (see ``OVoxelDataModule``).
    """

    def __init__(self, resolution: int, with_material: bool = False, with_mesh: bool = True):
        self.resolution = int(resolution)
        self.with_material = with_material
        self.with_mesh = with_mesh

    def __call__(self, raw: Mapping[str, Any]) -> dict:
        ov = sample_ovoxel(raw, self.resolution)
        name = fmt.ovoxel_field(self.resolution)
        coords = ov.coords
        if coords.numel() and (coords.min() < 0 or coords.max() >= self.resolution):
            raise ValueError(f"{name}: coords outside [0, {self.resolution})")
        dv = ov.dual_vertices
        if dv.numel() and (dv.min() < 0 or dv.max() > 1):
            raise ValueError(f"{name}: dual vertices outside [0, 1]")
        out = shape_sample(raw["__key__"], ov, quantize_dual_vertices)
        if self.with_material:
            feats = []
            for attr, ch in MATERIAL_ATTRS:
                a = ov.attrs.get(attr)
                if a is None:
                    raise KeyError(f"{name} has no material attribute {attr!r} (has {sorted(ov.attrs)})")
                a = a.reshape(len(coords), -1)
                if a.shape[1] != ch or a.dtype != torch.uint8:
                    raise ValueError(f"material attribute {attr!r}: {a.shape[1]} channels of {a.dtype}, "
                                     f"expected {ch} of uint8")
                feats.append(a)
            out["material_u8"] = torch.cat(feats, dim=1)
        if self.with_mesh:
            # textures only for material training; shape render losses need the geometry alone
            m = fmt.decode_mesh(raw[fmt.MESH], with_materials=self.with_material)
            mesh = {"vertices": torch.from_numpy(m["vertices"]), "faces": torch.from_numpy(m["faces"].astype(np.int64))}
            for k in ("face_uvs", "face_material"):
                if k in m:
                    mesh[k] = torch.from_numpy(m[k])
            if m["materials"]:
                mesh["materials"] = m["materials"]
            out["mesh"] = mesh
        return out


def collate_ovoxel(samples: list[dict]) -> dict:
    """Decoded O-Voxel samples → batch with ``shape`` (and ``material``) as compact :class:`SparseParts`;
    :func:`materialize` makes them ``shape`` SparseTensor (N, 6) float ``[dual vertices in [0, 1], flags
    0/1]`` and ``material`` (N, 6) float in [-1, 1] on the same structure."""
    batch: dict[str, Any] = {
        "keys": [s["key"] for s in samples],
        "num_voxels": torch.tensor([len(s["coords"]) for s in samples], dtype=torch.int64),
        "shape": _sparse_parts([s["shape_u8"] for s in samples], [s["coords"] for s in samples], "ovoxel_shape"),
    }
    if "material_u8" in samples[0]:
        batch["material"] = SparseParts(torch.cat([s["material_u8"] for s in samples], 0), share="shape",
                                        transform="signed_u8")
    if "mesh" in samples[0]:
        batch["meshes"] = [s["mesh"] for s in samples]
    return batch


def _num_voxels(sample: dict) -> int:
    return int(sample["coords"].shape[0])


# --------------------------------------------------------------------------------------------------
# latent samples


class LatentDecoder:
    """Raw latent sample → ``{key, coords?, latent?, shape_latent?, ss?, cond?, image?, view?}`` (picklable).

    ``latent``: (L, C) features of ``latent_{latent}.npz`` at ``coords`` (L, 3); ``shape_latent``: the
    features of ``latent_{concat_latent}.npz`` (the material flow's shape latent; same coords required); ``ss``: dense
    ``ss_{ss}.npy`` tensor; ``cond``: precomputed prompt features ``cond_{cond}.npy`` — per view (V, N, C)
    arrays give the (N, C) features of the chosen view; ``image``: one prompt view, official crop
    (:func:`trellis2.render.crop.crop_view`: square bbox crop, LANCZOS resize, premultiplied RGB (3, S, S) in
    [0, 1]). One view per sample — uniformly random when ``random_view``, else view 0 — shared by ``image``
    and per-view ``cond``; its index is ``view``.
    """

    def __init__(self, latent: Optional[str] = None, ss: Optional[str] = None, cond: Optional[str] = None,
                 image_size: Optional[int] = None, random_view: bool = False, seed: int = 0,
                 concat_latent: Optional[str] = None):
        if not (latent or ss):
            raise ValueError("LatentDecoder needs latent and/or ss names")
        if concat_latent and not latent:
            raise ValueError("LatentDecoder: concat_latent needs latent")
        self.latent, self.ss, self.cond, self.concat_latent = latent, ss, cond, concat_latent
        self.image_size, self.random_view = image_size, random_view
        self.views = ViewSampler(image_size or 1, random_view=random_view, seed=seed)

    def __call__(self, raw: Mapping[str, Any]) -> dict:
        out: dict[str, Any] = {"key": raw["__key__"]}
        if self.latent:
            z = fmt.decode_npz(raw[fmt.latent_field(self.latent)])
            feats, coords = z["feats"], z["coords"]
            if feats.ndim != 2 or coords.shape != (len(feats), 3):
                raise ValueError(f"latent {self.latent}: feats {feats.shape} / coords {coords.shape} mismatch")
            if not np.isfinite(feats).all():
                raise ValueError(f"latent {self.latent}: non-finite features")
            out["latent"] = torch.from_numpy(feats.astype(np.float32))
            out["coords"] = torch.from_numpy(coords.astype(np.int32))
        if self.concat_latent:
            z2 = fmt.decode_npz(raw[fmt.latent_field(self.concat_latent)])
            if not np.array_equal(z2["coords"], coords):
                raise ValueError(f"latent {self.concat_latent}: coords differ from those of latent {self.latent}")
            if z2["feats"].ndim != 2 or not np.isfinite(z2["feats"]).all():
                raise ValueError(f"latent {self.concat_latent}: bad or non-finite features {z2['feats'].shape}")
            out["shape_latent"] = torch.from_numpy(z2["feats"].astype(np.float32))
        if self.ss:
            out["ss"] = torch.from_numpy(np.asarray(fmt.decode_npy(raw[fmt.ss_field(self.ss)]), dtype=np.float32))
        view = None
        if self.image_size:
            view, out["image"] = self.views(raw)
        if self.cond:
            cond = np.asarray(fmt.decode_npy(raw[fmt.cond_field(self.cond)]), dtype=np.float32)
            if cond.ndim == 3:  # per view
                view = self.views.pick(len(cond), raw) if view is None else view
                if view >= len(cond):
                    raise IndexError(f"cond {self.cond}: features of {len(cond)} views, view {view} chosen")
                cond = cond[view]
            out["cond"] = torch.from_numpy(np.ascontiguousarray(cond))
        if view is not None:
            out["view"] = view
        return out


def collate_latent(samples: list[dict]) -> dict:
    batch: dict[str, Any] = {"keys": [s["key"] for s in samples]}
    if "latent" in samples[0]:
        batch["latent"] = _sparse_parts([s["latent"] for s in samples], [s["coords"] for s in samples])
        batch["num_tokens"] = torch.tensor([len(s["coords"]) for s in samples], dtype=torch.int64)
    if "shape_latent" in samples[0]:
        batch["shape_latent"] = SparseParts(torch.cat([s["shape_latent"] for s in samples], 0), share="latent")
    for k in ("ss", "cond", "image"):
        if k in samples[0]:
            batch[k] = torch.stack([s[k] for s in samples])
    if "view" in samples[0]:
        batch["views"] = torch.tensor([s["view"] for s in samples], dtype=torch.int64)
    return batch


def _num_tokens(sample: dict) -> int:
    return int(sample["coords"].shape[0]) if "coords" in sample else 1


# --------------------------------------------------------------------------------------------------
# DataModules


class ShardDataModule(LightningDataModule):
    """Common machinery: manifests, filters, mixing, rank/worker split, skip accounting."""

    def __init__(self, path: Optional[str] = None, datasets: Optional[Sequence[Any]] = None, *,
                 max_voxels: int = 1_000_000, max_batch_size: Optional[int] = None, num_workers: int = 2,
                 shuffle_buffer: int = 16, seed: int = 0, batches_per_epoch: Optional[int] = None,
                 train_split: str = "train", val_split: Optional[str] = "val", pin_memory: bool = False,
                 persistent_workers: bool = False, multiprocessing_context: Optional[str] = None,
                 synthetic: Optional[Mapping] = None):
        super().__init__()
        self.multiprocessing_context = multiprocessing_context
        self.specs = _specs(path, datasets)
        self.synthetic = dict(synthetic) if synthetic else None
        self.max_voxels = int(max_voxels)
        self.max_batch_size = max_batch_size
        self.num_workers = int(num_workers)
        self.shuffle_buffer = int(shuffle_buffer)
        self.seed = int(seed)
        self.batches_per_epoch = batches_per_epoch
        self.train_split, self.val_split = train_split, val_split
        self.pin_memory = pin_memory
        self.persistent_workers = persistent_workers and self.num_workers > 0
        self.skipped_samples = 0
        self.shard_errors = 0
        self._streams: dict[str, ShardStream] = {}

    # subclasses provide these
    def sample_filter(self) -> SampleFilter:  # pragma: no cover - abstract
        raise NotImplementedError

    def row_size(self, row: Mapping) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def make_decoder(self, train: bool):  # pragma: no cover - abstract
        raise NotImplementedError

    collate = staticmethod(collate_ovoxel)
    sample_size = staticmethod(_num_voxels)

    # -- setup -------------------------------------------------------------------------------------
    def prepare_data(self) -> None:
        """With ``synthetic`` set (``{num, seed, resolutions, num_views, view_size, workers, ...}``), make the
        dataset unless its folder holds a finished one: procedural assets, then ``prepare`` (which continues
        an interrupted preparation). Ctrl-C during the preparation is raised again as ``KeyboardInterrupt``
        once the finished samples are committed. Lightning calls this on one process per node; the others
        wait."""
        if not self.synthetic:
            return
        if len(self.specs) != 1:
            raise ValueError("synthetic data generation needs exactly one dataset path")
        out = Path(self.specs[0].path)
        if finished(out):
            return
        opts = dict(self.synthetic)
        assets = out.parent / (out.name + "_assets")
        write_synthetic_assets(assets, int(opts.pop("num", 16)), int(opts.pop("seed", 0)), opts.pop("kinds", None))
        opts.setdefault("resolutions", [getattr(self, "resolution", 64)])
        opts.setdefault("num_views", 0)
        opts.setdefault("val_fraction", 0.125)
        prepare_whole(PrepareConfig(inputs=[str(assets)], output=str(out), **opts))

    def _distributed(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            return int(trainer.global_rank), int(trainer.world_size)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def sources(self, split: str) -> list[ShardSource]:
        keep = self.sample_filter()
        out = []
        for i, spec in enumerate(self.specs):
            rows = [r for r in read_manifest(spec.path) if r.get("split") == split]
            kept = [r for r in rows if keep(r)]
            # only shards holding kept samples: a slot whose shards are all filtered out would never yield
            wanted = {r["shard"] for r in kept}
            shards = [str(p) for p in list_shards(spec.path, split) if p.name in wanted]
            name = spec.name or Path(spec.path).name or f"dataset{i}"
            if not shards or not kept:
                log.warning("dataset %s: no %s samples after filters (%d of %d kept, %d shards)", name, split,
                            len(kept), len(rows), len(shards))
                continue
            log.info("dataset %s/%s: %d of %d samples pass the filters, %d shards, weight %g", name, split,
                     len(kept), len(rows), len(shards), spec.weight)
            out.append(ShardSource(name, shards, kept, spec.weight))
        return out

    def make_stream(self, split: str, train: bool) -> Optional[ShardStream]:
        sources = self.sources(split)
        if not sources:
            return None
        rank, world = self._distributed()
        return ShardStream(
            sources, decode=self.make_decoder(train), size=self.sample_size, collate=self.collate,
            keep=self.sample_filter(), size_from_row=self.row_size, max_voxels=self.max_voxels,
            max_batch_size=self.max_batch_size, mode="train" if train else "eval",
            shuffle_buffer=self.shuffle_buffer, seed=self.seed, batches_per_rank=self.batches_per_epoch if train else None,
            num_workers=self.num_workers, rank=rank, world_size=world)

    def setup(self, stage: Optional[str] = None) -> None:
        if stage in (None, "fit") and "train" not in self._streams:
            stream = self.make_stream(self.train_split, train=True)
            if stream is None:
                raise ValueError(f"no {self.train_split} samples in {[s.path for s in self.specs]} after filters")
            self._streams["train"] = stream
        if stage in (None, "fit", "validate") and self.val_split and "val" not in self._streams:
            stream = self.make_stream(self.val_split, train=False)
            if stream is not None:
                self._streams["val"] = stream

    def _loader(self, which: str) -> EpochLoader:
        stream = self._streams[which]
        trainer = getattr(self, "trainer", None)
        epoch_fn = (lambda: int(self.trainer.current_epoch)) if trainer is not None else None
        # under a trainer the compact parts travel to the device and become SparseTensors there
        # (on_after_batch_transfer); iterated directly, the loader hands out SparseTensors itself
        return EpochLoader(stream, batch_size=None, num_workers=self.num_workers, pin_memory=self.pin_memory,
                           persistent_workers=self.persistent_workers, epoch_fn=epoch_fn,
                           multiprocessing_context=self.multiprocessing_context if self.num_workers else None,
                           finalize=None if trainer is not None else materialize)

    def train_dataloader(self) -> EpochLoader:
        if "train" not in self._streams:
            self.setup("fit")
        return self._loader("train")

    def val_dataloader(self):
        if "val" not in self._streams:
            self.setup("validate")
        if "val" not in self._streams:
            return []
        return self._loader("val")

    # -- accounting --------------------------------------------------------------------------------
    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        if isinstance(batch, dict):
            n, e = int(batch.get("num_skipped", 0)), int(batch.get("num_shard_errors", 0))
            if n or e:
                self.skipped_samples += n
                self.shard_errors += e
                log.warning("data: skipped %d corrupt samples and %d broken shard reads so far",
                            self.skipped_samples, self.shard_errors)
        return materialize(batch)

    def state_dict(self) -> dict:
        return {"skipped_samples": self.skipped_samples, "shard_errors": self.shard_errors}

    def load_state_dict(self, state: dict) -> None:
        self.skipped_samples = int(state.get("skipped_samples", 0))
        self.shard_errors = int(state.get("shard_errors", 0))


@DATAMODULES.register("ovoxel")
class OVoxelDataModule(ShardDataModule):
    """O-Voxel shards for shape / material SC-VAE training.

    Batches: ``shape`` SparseTensor (N, 6) = [dual vertices, flags]; ``material`` SparseTensor (N, 6) in
    [-1, 1] if ``with_material``; ``meshes`` (normalised GT meshes for render losses) if ``with_mesh``;
    ``num_voxels`` per sample; ``keys``. ``max_voxels`` is the voxel budget of one micro-batch.
    """

    def __init__(self, path: Optional[str] = None, datasets: Optional[Sequence[Any]] = None, *,
                 resolution: int = 256, with_material: bool = False, with_mesh: bool = True,
                 min_voxels: Optional[int] = None, max_sample_voxels: Optional[int] = None,
                 max_faces: Optional[int] = None, min_score: Optional[float] = None,
                 require_maps: Sequence[str] = (), **kwargs):
        super().__init__(path, datasets, **kwargs)
        self.resolution = int(resolution)
        self.with_material, self.with_mesh = with_material, with_mesh
        self._filter = SampleFilter(resolution=self.resolution, min_voxels=min_voxels,
                                    max_voxels=max_sample_voxels, max_faces=max_faces, min_score=min_score,
                                    require_material=with_material, require_maps=tuple(require_maps))

    def sample_filter(self) -> SampleFilter:
        return self._filter

    def row_size(self, row: Mapping) -> int:
        return int(row[voxel_count_key(self.resolution)])

    def make_decoder(self, train: bool) -> OVoxelDecoder:
        return OVoxelDecoder(self.resolution, self.with_material, self.with_mesh)


