"""The tiny image-to-3D generator trained end to end on a CPU, then prompted with a view of a training asset.

:func:`train_tiny_generator` runs, in one process, the stages users run one by one:

1. **data** — ``num_assets`` synthetic PBR assets (:func:`trellis2.data.synthetic.write_synthetic_assets`)
   prepared into shards at ``resolution``³ with rendered views (:func:`trellis2.data.prepare.prepare`), all in the
   training split;
2. **conditioner** — a tiny random DINOv3 ViT saved with ``save_pretrained`` (no download): the one image
   encoder of the three flows and of the pipeline;
3. **scvae_stage1**, **scvae_material_stage1**, **ss_vae** — the experiments of the same names with their
   ``debug=fast`` tiny setups, on those shards (``trellis2.train.run.train``), with the learning rates of
   :data:`DEFAULT_LR`, decayed to 0 over the run for the experiments of :data:`COSINE_DECAY`, and the system
   settings of :data:`SYSTEM_OVERRIDES` (the material SC-VAE decodes the posterior mean in training);
4. **encode** — shape and material latents of every asset with the trained encoders and their statistics
   (:func:`trellis2.data.encode.encode_dataset`), joined into one latent set
   (:func:`trellis2.data.latents.join_latents`);
5. **ss_flow**, **shape_flow_512**, **material_flow_512** — the flow experiments (``debug=fast``) on the
   shards / latents, with the frozen VAEs of step 3 and the conditioner of step 2;
6. **export** — each module's EMA weights (:func:`trellis2.models.weights.export_checkpoint`) into a pipeline
   folder in trellis2's own layout (``pipeline.yaml`` + exported modules, :mod:`trellis2.pipelines.spec`);
7. **generate** — :class:`~trellis2.pipelines.image_to_3d.ImageTo3DPipeline` from that folder (type
   ``512``; the official sampler parameters with :data:`SAMPLER_OVERRIDES`) on the rendered view of largest
   foreground (:func:`views_by_foreground`) of asset ``prompt_asset`` in the crop the flows were trained on (the pipeline's own preprocessing is skipped),
   written as a GLB;
8. **evaluate** — the GLB's mesh distance (MD, :func:`trellis2.metrics.geometry.mesh_distance`) to every
   training asset, the shape SC-VAE's reconstruction MD of the prompted asset (its latent decoded by the
   exported decoder), the base-colour PSNR of the GLB against the asset on the 4 evaluation views
   (:func:`trellis2.metrics.render_metrics.textured_material_images`), the verdicts, and a picture prompt →
   result (:func:`trellis2.pipelines.preview.render_preview`).

Every stage is timed (wall and process CPU seconds) into ``summary.json`` in the output folder. The
step counts of the training stages are :data:`DEFAULT_STEPS` times ``steps_scale``. :func:`evaluate_generations`
prompts a finished run with every asset, from one or several of its views.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch
import transformers
import yaml
from PIL import Image
from tqdm.auto import tqdm

from trellis2.train.config import compose_config
from trellis2.data import format as fmt
from trellis2.data.datamodules import OVoxelDecoder, collate_ovoxel, materialize
from trellis2.data.encode import encode_dataset
from trellis2.data.latents import join_latents
from trellis2.data.prepare import PrepareConfig, prepare
from trellis2.data.shards import list_shards
from trellis2.data.stream import SkipStats, iter_shard_samples
from trellis2.data.synthetic import write_synthetic_assets
from trellis2.data.views import ViewSampler
from trellis2.metrics import psnr
from trellis2.metrics.geometry import mesh_distance
from trellis2.metrics.render_metrics import textured_material_images
from trellis2.models.loading import load_model
from trellis2.models.scvae import SCVAEEncoder, encode_shape_features
from trellis2.models.scvae.mesh import decoded_ovoxels
from trellis2.models.weights import export_checkpoint
from trellis2.ovoxel import load_asset, ovoxel_to_mesh
from trellis2.pipelines.image_to_3d import ImageTo3DPipeline
from trellis2.pipelines.preview import render_preview
from trellis2.flow.samplers import MULTI_MODES
from trellis2.pipelines.release import OFFICIAL_SAMPLER_PARAMS, STAGES
from trellis2.render import load_textured_mesh, textured_mesh_from_asset
from trellis2.train.run import train

__all__ = ["TinyGeneratorConfig", "DEFAULT_STEPS", "DEFAULT_LR", "SYSTEM_OVERRIDES", "SAMPLER_OVERRIDES", "COSINE_DECAY",
           "TRAINING_STAGES", "train_tiny_generator", "views_by_foreground", "evaluate_generations",
           "generation_table"]

TRAINING_STAGES = ("scvae_stage1", "scvae_material_stage1", "ss_vae", "ss_flow", "shape_flow_512",
                   "material_flow_512")
"""The experiments trained, in order (each with ``debug=fast``)."""

DEFAULT_STEPS = {"scvae_stage1": 300, "scvae_material_stage1": 250, "ss_vae": 1500, "ss_flow": 1500,
                 "shape_flow_512": 8000, "material_flow_512": 1500}
"""Optimiser steps per experiment at ``steps_scale=1``."""

DEFAULT_LR = {"scvae_stage1": 5e-3, "scvae_material_stage1": 1e-3, "ss_vae": 5e-3, "ss_flow": 2e-3,
              "shape_flow_512": 2e-3, "material_flow_512": 2e-3}
"""AdamW learning rates of the tiny models (the experiments' own 1e-4 are the paper-size rates). The material
SC-VAE diverges per asset at 2e-3 and more (one asset's base colour falls to 10 dB)."""

SYSTEM_OVERRIDES = {"scvae_material_stage1": {"sample_posterior": False}}
"""System settings of the tiny fits besides the learning rate: the material SC-VAE fits the posterior mean (a
short fit keeps a wide posterior, and a decoder trained on its samples decodes the mean several dB worse)."""

SAMPLER_OVERRIDES = {"shape_slat": {"guidance_strength": 1.0}}
"""Pipeline sampler parameters replacing the official ones (per stage): the tiny shape flow samples without
classifier-free guidance. Its 7.5 extrapolates the memorised latents away from the unconditional prediction and
amplifies the flow's small errors (one training draw: generated MD 1.7-6.9x the SC-VAE's reconstruction over 4
noise seeds with guidance 7.5, 1.0-1.35x without)."""

COSINE_DECAY = ("scvae_stage1", "ss_vae", "ss_flow", "shape_flow_512", "material_flow_512")
"""Experiments whose learning rate decays to 0 over their steps (``warmup_cosine``; the others keep it
constant): memorising 8 assets needs the final weights to settle, and the decoders downstream of the flows
are sensitive to small latent errors."""

# the tiny random DINOv3 shared by the three flows and the pipeline (its width = the flows' cond_channels)
CONDITIONER = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
               "num_register_tokens": 4, "patch_size": 16}


@dataclass
class TinyGeneratorConfig:
    """Settings of :func:`train_tiny_generator` (saved into ``summary.json``)."""

    num_assets: int = 8
    seed: int = 0
    resolution: int = 64          # O-Voxel grid of the shards; SC-VAE latents on resolution/16
    num_views: int = 4            # rendered prompt views per asset
    view_size: int = 96
    image_size: int = 64          # the conditioner's input side
    steps_scale: float = 1.0
    steps: dict = field(default_factory=dict)   # per-experiment step counts replacing DEFAULT_STEPS × scale
    lr: dict = field(default_factory=dict)      # per-experiment learning rates replacing DEFAULT_LR
    sampler_steps: int = 12       # sampling steps of each pipeline stage
    prompt_asset: int = 0
    md_points: int = 20000
    eval_image_size: int = 256
    texture_size: int = 256
    md_ratio_bound: float = 3.0
    psnr_bound_db: float = 20.0
    ema_decay: float = 0.99       # of the exported EMA weights (the experiments' 0.9999 needs ~1e4 steps)
    threads: Optional[int] = 1    # torch intra-op threads during the run (1: fastest on a busy CPU); None: as is
    progress: bool = True

    def steps_of(self, stage: str) -> int:
        if stage in self.steps:
            return max(1, int(self.steps[stage]))
        return max(1, int(round(DEFAULT_STEPS[stage] * float(self.steps_scale))))

    def lr_of(self, stage: str) -> float:
        return float(self.lr.get(stage, DEFAULT_LR[stage]))


class _Clock:
    """Wall and process CPU seconds per stage; one tqdm bar over the stages."""

    def __init__(self, names: Sequence[str], progress: bool):
        self.timings: dict[str, dict[str, float]] = {}
        self.bar = tqdm(total=len(names), desc="train_tiny_generator", disable=not progress)

    def run(self, name: str, fn, *args, **kwargs):
        self.bar.set_description(name)
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args, **kwargs)
        self.timings[name] = {"wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2)}
        self.bar.update(1)
        return out


def _train(experiment: str, run_dir: Path, overrides: Sequence[str], steps: int, lr: float, ema: float) -> Path:
    system = [f"system.{k}={json.dumps(v)}" for k, v in SYSTEM_OVERRIDES.get(experiment, {}).items()]
    if experiment in COSINE_DECAY:
        system.append(f"system.scheduler={{name:warmup_cosine,total_steps:{steps}}}")
    cfg = compose_config([f"+experiment={experiment}", "debug=fast", f"trainer.max_steps={steps}", *system,
                          f"callbacks.ema.decay={ema}",
                          "trainer.limit_val_batches=0", "trainer.accumulate_grad_batches=1",
                          "trainer.precision=32-true", "trainer.plugins=null",  # reduced precision is slow on CPUs
                          f"system.optimizer.lr={lr}", "logger=csv", *overrides], output_dir=run_dir)
    summary = train(cfg)
    if summary["status"] != "finished" or summary["last_checkpoint"] is None:
        raise RuntimeError(f"{experiment}: training did not finish ({summary['status']}); see {run_dir}")
    return Path(summary["last_checkpoint"])


def _prepare_data(cfg: TinyGeneratorConfig, out: Path) -> Path:
    write_synthetic_assets(out / "assets", cfg.num_assets, cfg.seed, progress=cfg.progress)
    summary = prepare(PrepareConfig(inputs=[str(out / "assets")], output=str(out / "shards"),
                                    resolutions=[cfg.resolution], num_views=cfg.num_views, view_size=cfg.view_size,
                                    val_fraction=0.0, seed=cfg.seed, progress=cfg.progress))
    if summary["failed"]:
        raise RuntimeError(f"data preparation failed for {summary['failed']} asset(s); see {out / 'shards'}")
    return out / "shards"


def _save_conditioner(cfg: TinyGeneratorConfig, path: Path) -> Path:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        vit = transformers.DINOv3ViTModel(transformers.DINOv3ViTConfig(**CONDITIONER, image_size=cfg.image_size))
    vit.eval().save_pretrained(str(path))
    return path


def _encode(cfg: TinyGeneratorConfig, shards: Path, out: Path, shape_ckpt: Path, material_ckpt: Path) -> Path:
    res = cfg.resolution
    for kind, ckpt in (("shape", shape_ckpt), ("material", material_ckpt)):
        encoder = load_model(ckpt, export="encoder", expect=SCVAEEncoder)
        encode_dataset(encoder, shards, out / f"latents_{kind}", f"{kind}_{res}", res, kind=kind,
                       splits=("train",), progress=cfg.progress)
    join_latents(out / "latents_shape", [out / "latents_material"], out / "latents", splits=("train",),
                 progress=cfg.progress)
    return out / "latents"


def _stats(path: Path) -> dict:
    stats = json.loads(path.read_text())
    return {"mean": [float(v) for v in stats["mean"]], "std": [max(float(v), 1e-6) for v in stats["std"]]}


def _write_pipeline(cfg: TinyGeneratorConfig, root: Path, exports: Mapping[str, Path], latents: Path,
                    conditioner: Path) -> Path:
    """``pipeline.yaml`` over the exported modules (paths relative to ``root``)."""
    rel = {k: str(v.relative_to(root).with_suffix("")) for k, v in exports.items()}
    res = cfg.resolution
    args = {
        "models": {
            "sparse_structure_flow_model": rel["ss_flow"],
            "sparse_structure_decoder": rel["ss_decoder"],
            "shape_slat_flow_model_512": rel["shape_flow"],
            "shape_slat_flow_model_1024": rel["shape_flow"],
            "shape_slat_decoder": rel["shape_decoder"],
            "tex_slat_flow_model_512": rel["material_flow"],
            "tex_slat_flow_model_1024": rel["material_flow"],
            "tex_slat_decoder": rel["material_decoder"],
        },
        **{f"{s}_sampler": {"name": "euler", "params": {**OFFICIAL_SAMPLER_PARAMS[s], "steps": int(cfg.sampler_steps),
                                                        **SAMPLER_OVERRIDES.get(s, {})}}
           for s in STAGES},
        "shape_slat_normalization": _stats(latents / f"latent_shape_{res}_stats.json"),
        "tex_slat_normalization": _stats(latents / f"latent_material_{res}_stats.json"),
        "image_cond_model": {"name": "dinov3", "args": {"model_name": str(conditioner.relative_to(root)),
                                                        "image_size": int(cfg.image_size)}},
        "rembg_model": {"name": "none", "args": {}},
        "default_pipeline_type": "512",
        "low_vram": True,
    }
    (root / "pipeline.yaml").write_text(yaml.safe_dump(args, sort_keys=False))
    return root


def _export(checkpoints: Mapping[str, Path], root: Path) -> dict[str, Path]:
    def one(stage: str, module: str) -> Path:
        written = export_checkpoint(checkpoints[stage], root / "modules" / stage, modules=[module])
        return next(p for p in written if p.suffix == ".safetensors")

    return {"ss_flow": one("ss_flow", "model"), "ss_decoder": one("ss_vae", "decoder"),
            "shape_flow": one("shape_flow_512", "model"), "shape_decoder": one("scvae_stage1", "decoder"),
            "material_flow": one("material_flow_512", "model"),
            "material_decoder": one("scvae_material_stage1", "decoder")}


def _raw_samples(shards: Path, assets: Sequence[Path]) -> list[dict]:
    """The shard sample of each asset file, in the order of ``assets`` (samples are keyed by content hash)."""
    raws = iter_shard_samples([str(p) for p in list_shards(shards, "train")], SkipStats())
    by_source = {Path(fmt.decode_json(r[fmt.META])["source"]).name: r for r in raws}
    missing = [a.name for a in assets if a.name not in by_source]
    if missing:
        raise RuntimeError(f"{shards}: no prepared sample of {missing}")
    return [by_source[a.name] for a in assets]


def views_by_foreground(raw: Mapping[str, Any]) -> list[int]:
    """The rendered views of a shard sample, largest foreground (pixels of ``alpha > 0``) first; ties in view
    order. A view that sees a thin asset edge-on is almost empty: it comes last."""
    areas = [int((fmt.decode_image(raw[name])[..., 3] > 0).sum()) for name in fmt.view_fields(raw)]
    return sorted(range(len(areas)), key=lambda i: (-areas[i], i))


def _prompt_image(raw: Mapping[str, Any], size: int, view: Optional[int] = None) -> Image.Image:
    """Rendered view ``view`` (None: the one of largest foreground) of a shard sample with the crop the flows
    were trained on (``crop_view``: square box around ``alpha > 0``, premultiplied, ``size``²). The pipeline's
    own preprocessing crops around ``alpha > 0.8``, which the synthetic assets' translucent materials may not
    reach."""
    _, image = ViewSampler(size, random_view=False)(raw, views_by_foreground(raw)[0] if view is None else view)
    return Image.fromarray((image.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8), "RGB")


@torch.no_grad()
def _reconstruction_mesh(raw: Mapping[str, Any], resolution: int, encoder_ckpt: Path, decoder_path: Path):
    """The shape SC-VAE's reconstruction of one shard sample: posterior mean → exported decoder → mesh."""
    encoder = load_model(encoder_ckpt, export="encoder", expect=SCVAEEncoder).eval()
    decoder = load_model(decoder_path).eval()
    x = materialize(collate_ovoxel([OVoxelDecoder(resolution, with_mesh=False)(raw)]))["shape"]
    z = encoder(x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:6] > 0.5)), sample_posterior=False).latent
    dec = decoder(z)
    ov = decoded_ovoxels(dec.out, decoder.heads(dec.out), resolution)[0]
    return ovoxel_to_mesh(ov.cpu(), oriented=True)


def _md(pred_v, pred_f, gt, points: int, seed: int) -> float:
    return float(mesh_distance(np.asarray(pred_v, np.float64), np.asarray(pred_f, np.int64),
                               np.asarray(gt.vertices, np.float64), np.asarray(gt.faces, np.int64),
                               n_points=points, seed=seed).reported)


def _picture(prompt: Image.Image, preview: Path, out: Path) -> Path:
    """The prompt view (premultiplied: on black) left of the 2 × 4 preview sheet of the generated GLB."""
    sheet = Image.open(preview).convert("RGB")
    side = sheet.height
    left = prompt.convert("RGB").resize((side, side), Image.Resampling.LANCZOS)
    canvas = Image.new("RGB", (side + sheet.width, side), (255, 255, 255))
    canvas.paste(left, (0, 0))
    canvas.paste(sheet, (side, 0))
    canvas.save(out)
    return out


def _base_color_psnr(gen, gt, size: int) -> np.ndarray:
    """Per-view base-colour PSNR (dB) of a textured mesh against an asset, on the evaluation views."""
    pred = textured_material_images(gen, image_size=size)["base_color"]
    return psnr(pred, textured_material_images(textured_mesh_from_asset(gt), image_size=size)["base_color"]).numpy()


def evaluate_generations(run_dir: Union[str, Path], *, assets: Optional[Sequence[int]] = None,
                         view_counts: Sequence[int] = (1,), modes: Sequence[str] = ("stochastic",),
                         seed: Optional[int] = None, progress: bool = True) -> dict:
    """Prompt a finished tiny-generator run (``run_dir`` of :func:`train_tiny_generator`) with views of its
    own assets: for each asset (``assets``: indices; None: all) and each count k of ``view_counts``, its k views
    of largest foreground, generated in each multi-image mode of ``modes`` (one generation for k = 1, where the
    modes agree). Each generation's MD to its asset, the ratio to the shape SC-VAE's reconstruction MD of the
    asset, base-colour PSNR and process CPU seconds; GLBs under ``run_dir/evaluations``.

    Returns ``{"rows": [{asset, file, views, view_indices, mode, md, recon_md, md_ratio, base_color_psnr_db,
    md_smallest_to_asset, cpu_s}, ...], "config": ..., "cpu_s_per_mode": {views: {mode: mean}}}``."""
    run = Path(run_dir)
    summary_path = run / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"{run}: no summary.json (not a finished train_tiny_generator run)")
    summary = json.loads(summary_path.read_text())
    cfg = TinyGeneratorConfig(**{k: v for k, v in summary["config"].items()
                                 if k in TinyGeneratorConfig.__dataclass_fields__})
    seed = cfg.seed if seed is None else int(seed)
    files = sorted((run / "assets").glob("*.glb"))
    raws = _raw_samples(run / "shards", files)
    gts = [load_asset(p) for p in files]
    chosen = list(range(len(files))) if assets is None else [int(a) for a in assets]
    bad = [a for a in chosen if not 0 <= a < len(files)]
    if bad:
        raise ValueError(f"assets {bad} out of range: the run has {len(files)} assets")
    counts = sorted({int(k) for k in view_counts})
    if not counts or counts[0] < 1 or counts[-1] > cfg.num_views:
        raise ValueError(f"view counts must be in [1, {cfg.num_views}] (the views rendered per asset), got {counts}")
    pipe_root = run / "pipeline"
    pipe = ImageTo3DPipeline.from_pretrained(pipe_root)
    decoder = pipe_root / (yaml.safe_load((pipe_root / "pipeline.yaml").read_text())["models"]["shape_slat_decoder"]
                           + ".safetensors")
    out = run / "evaluations"
    out.mkdir(exist_ok=True)
    jobs = [(a, k, m) for a in chosen for k in counts for m in (modes[:1] if k == 1 else modes)]
    rows, recon = [], {}
    previous = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    try:
        for a, k, mode in tqdm(jobs, desc="evaluate_generations", disable=not progress):
            if a not in recon:
                rec_v, rec_f = _reconstruction_mesh(raws[a], cfg.resolution, Path(summary["checkpoints"]["scvae_stage1"]),
                                                    decoder)
                recon[a] = _md(rec_v.numpy(), rec_f.numpy(), gts[a], cfg.md_points, cfg.seed)
            order = views_by_foreground(raws[a])[:k]
            images = [_prompt_image(raws[a], cfg.image_size, v) for v in order]
            c0 = time.process_time()
            result = pipe.run(images if k > 1 else images[0], seed=seed, preprocess=False, multi_image=mode,
                              progress=False)
            cpu_s = time.process_time() - c0
            glb = out / f"asset{a}_views{k}_{mode}_seed{seed}.glb"
            pipe.export_glb(result, glb, texture_size=cfg.texture_size, progress=False)
            gen = load_textured_mesh(glb, normalize=False)
            md_all = [_md(gen.vertices.numpy(), gen.faces.numpy(), gt, cfg.md_points, cfg.seed) for gt in gts]
            rows.append({"asset": a, "file": files[a].name, "views": k, "view_indices": order, "mode": mode,
                         "md": md_all[a], "recon_md": recon[a],
                         "md_ratio": md_all[a] / recon[a] if recon[a] > 0 else float("inf"),
                         "md_smallest_to_asset": bool(all(md_all[a] < m for i, m in enumerate(md_all) if i != a)),
                         "base_color_psnr_db": float(_base_color_psnr(gen, gts[a], cfg.eval_image_size).mean()),
                         "cpu_s": round(cpu_s, 3)})
    finally:
        torch.set_num_threads(previous)
    per_mode: dict[str, dict[str, float]] = {}
    for r in rows:
        per_mode.setdefault(str(r["views"]), {}).setdefault(r["mode"], []).append(r["cpu_s"])
    return {"run": str(run), "seed": seed, "config": asdict(cfg), "rows": rows,
            "cpu_s_per_mode": {k: {m: round(float(np.mean(v)), 3) for m, v in d.items()} for k, d in per_mode.items()}}


def generation_table(result: Mapping[str, Any]) -> str:
    """:func:`evaluate_generations`' rows as a Markdown table: per asset, MD ratio / base-colour PSNR of each
    view count and mode, their means and the CPU seconds of one generation."""
    rows = result["rows"]
    columns = sorted({(r["views"], r["mode"]) for r in rows}, key=lambda c: (c[0], MULTI_MODES.index(c[1])))
    label = {c: ("1 view" if c[0] == 1 else f"{c[0]} views {c[1]}") for c in columns}
    lines = ["| asset | recon MD ×1e-6 | " + " | ".join(f"{label[c]}: MD ratio / PSNR dB" for c in columns) + " |",
             "|---|---:|" + "---:|" * len(columns)]
    cell = {(r["asset"], r["views"], r["mode"]): r for r in rows}
    for a in sorted({r["asset"] for r in rows}):
        first = next(r for r in rows if r["asset"] == a)
        vals = [cell[(a, *c)] for c in columns]
        lines.append(f"| {a} ({first['file']}) | {first['recon_md']:.2f} | "
                     + " | ".join(f"{v['md_ratio']:.2f} / {v['base_color_psnr_db']:.1f}" for v in vals) + " |")
    means = []
    for c in columns:
        col = [r for r in rows if (r["views"], r["mode"]) == c]
        means.append(f"{sum(r['md_ratio'] for r in col) / len(col):.2f} / "
                     f"{sum(r['base_color_psnr_db'] for r in col) / len(col):.1f}")
    lines.append("| mean | | " + " | ".join(means) + " |")
    cpu = result["cpu_s_per_mode"]
    lines.append("| CPU s per generation | | " + " | ".join(f"{cpu[str(c[0])][c[1]]:.2f}" for c in columns) + " |")
    return "\n".join(lines)


def _evaluate(cfg: TinyGeneratorConfig, out: Path, raws: list[dict], glb: Path, shape_ckpt: Path,
              shape_decoder: Path) -> dict:
    assets = sorted((out / "assets").glob("*.glb"))  # the order of ``raws``
    keys = [r["__key__"] for r in raws]
    gts = [load_asset(p) for p in assets]
    gen = load_textured_mesh(glb, normalize=False)
    gen_v, gen_f = gen.vertices.numpy(), gen.faces.numpy()
    p = cfg.prompt_asset
    md_all = [_md(gen_v, gen_f, gt, cfg.md_points, cfg.seed) for gt in gts]
    rec_v, rec_f = _reconstruction_mesh(raws[p], cfg.resolution, shape_ckpt, shape_decoder)
    recon_md = _md(rec_v.numpy(), rec_f.numpy(), gts[p], cfg.md_points, cfg.seed)
    views_db = _base_color_psnr(gen, gts[p], cfg.eval_image_size)
    md_prompt = md_all[p]
    others = [m for i, m in enumerate(md_all) if i != p]
    verdicts = {
        "md_within_bound": bool(md_prompt <= cfg.md_ratio_bound * recon_md),
        "md_smallest_to_prompted_asset": bool(all(md_prompt < m for m in others)),
        "base_color_psnr_over_bound": bool(float(views_db.mean()) >= cfg.psnr_bound_db),
    }
    return {
        "prompt_asset": {"index": p, "key": keys[p], "file": assets[p].name},
        "assets": [a.name for a in assets],
        "md_to_each_asset": md_all,
        "md_prompted": md_prompt,
        "scvae_recon_md_prompted": recon_md,
        "md_ratio_to_recon": md_prompt / recon_md if recon_md > 0 else float("inf"),
        "base_color_psnr_db": float(views_db.mean()),
        "base_color_psnr_per_view_db": [float(v) for v in views_db],
        "verdicts": {**verdicts, "all": all(verdicts.values())},
    }


def train_tiny_generator(out_dir: Union[str, Path], config: Optional[TinyGeneratorConfig] = None) -> dict:
    """Run the whole chain into ``out_dir`` (see the module docstring); returns the summary (also written to
    ``out_dir/summary.json``). The pipeline folder is ``out_dir/pipeline``, the GLB ``out_dir/generated.glb``
    and the picture prompt → result ``out_dir/prompt_to_result.png``."""
    cfg = config or TinyGeneratorConfig()
    previous = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    try:
        return _run(cfg, Path(out_dir).resolve())
    finally:
        torch.set_num_threads(previous)


def _run(cfg: TinyGeneratorConfig, out: Path) -> dict:
    if (out / "summary.json").exists() or (out / "shards").exists():
        raise FileExistsError(f"{out} already holds a run; choose another output folder or delete it")
    if not 0 <= cfg.prompt_asset < cfg.num_assets:
        raise ValueError(f"prompt_asset must be in [0, {cfg.num_assets}), got {cfg.prompt_asset}")
    out.mkdir(parents=True, exist_ok=True)
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    names = ["data", "conditioner", *TRAINING_STAGES[:3], "encode", *TRAINING_STAGES[3:], "export", "generate",
             "evaluate"]
    clock = _Clock(names, cfg.progress)
    res, grid = cfg.resolution, cfg.resolution // 16  # the SC-VAE latent grid
    pipe_root = out / "pipeline"
    runs = out / "runs"

    shards = clock.run("data", _prepare_data, cfg, out)
    dino = clock.run("conditioner", _save_conditioner, cfg, pipe_root / "conditioner")
    common = [f"data.path={shards}", f"data.resolution={res}", "data.synthetic=null"]
    ckpt: dict[str, Path] = {}
    for stage in TRAINING_STAGES[:2]:
        ckpt[stage] = clock.run(stage, _train, stage, runs / stage, [*common, "data.max_voxels=200000"],
                                cfg.steps_of(stage), cfg.lr_of(stage), cfg.ema_decay)
    # the SS VAE on 2·grid occupancies: the `512` pipeline max-pools its decoded occupancy onto the latent grid
    ckpt["ss_vae"] = clock.run("ss_vae", _train, "ss_vae", runs / "ss_vae",
                               [*common, f"data.grid={2 * grid}", "data.batch_size=4"],
                               cfg.steps_of("ss_vae"), cfg.lr_of("ss_vae"), cfg.ema_decay)
    latents = clock.run("encode", _encode, cfg, shards, out, ckpt["scvae_stage1"], ckpt["scvae_material_stage1"])

    ss_vae = export_checkpoint(ckpt["ss_vae"], out / "frozen" / "ss_vae")
    frozen_ss = {p.stem: p for p in ss_vae if p.suffix == ".safetensors"}
    cond = [f"system.conditioner.model={dino}", "system.conditioner.random_init=null",
            f"system.conditioner.image_size={cfg.image_size}", f"data.image_size={cfg.image_size}"]
    ckpt["ss_flow"] = clock.run("ss_flow", _train, "ss_flow", runs / "ss_flow", [
        *common, *cond, f"data.grid={2 * grid}", "data.batch_size=8", f"model.resolution={2 * grid // 4}",
        f"system.ss_vae.encoder_weights={frozen_ss['encoder']}", f"system.ss_vae.decoder_weights={frozen_ss['decoder']}"],
        cfg.steps_of("ss_flow"), cfg.lr_of("ss_flow"), cfg.ema_decay)
    lat = [f"data.path={latents}", "data.synthetic=null", "data.max_voxels=100000", *cond]
    ckpt["shape_flow_512"] = clock.run("shape_flow_512", _train, "shape_flow_512", runs / "shape_flow_512", [
        *lat, f"data.latent=shape_{res}", f"system.scvae_weights={ckpt['scvae_stage1']}",
        f"system.scvae.decoder.resolution={res}"], cfg.steps_of("shape_flow_512"), cfg.lr_of("shape_flow_512"),
        cfg.ema_decay)
    ckpt["material_flow_512"] = clock.run("material_flow_512", _train, "material_flow_512", runs / "material_flow_512", [
        *lat, f"data.latent=material_{res}", f"data.concat_latent=shape_{res}",
        f"system.scvae_weights={ckpt['scvae_material_stage1']}", f"system.shape_scvae_weights={ckpt['scvae_stage1']}",
        f"system.shape_scvae.decoder.resolution={res}"], cfg.steps_of("material_flow_512"),
        cfg.lr_of("material_flow_512"), cfg.ema_decay)

    exports = clock.run("export", _export, ckpt, pipe_root)
    _write_pipeline(cfg, pipe_root, exports, latents, dino)

    raws = _raw_samples(shards, sorted((out / "assets").glob("*.glb")))
    prompt_view = views_by_foreground(raws[cfg.prompt_asset])[0]
    prompt = _prompt_image(raws[cfg.prompt_asset], cfg.image_size, prompt_view)
    glb = out / "generated.glb"

    def _generate() -> dict:
        pipe = ImageTo3DPipeline.from_pretrained(pipe_root)
        result = pipe.run(prompt, seed=cfg.seed, preprocess=False, progress=cfg.progress)
        pipe.export_glb(result, glb, texture_size=cfg.texture_size, progress=cfg.progress)
        result.image.save(out / "prompt.png")
        return result.info

    info = clock.run("generate", _generate)
    metrics = clock.run("evaluate", _evaluate, cfg, out, raws, glb, ckpt["scvae_stage1"], exports["shape_decoder"])
    preview = render_preview(glb, out / "preview.png")
    picture = _picture(prompt, preview, out / "prompt_to_result.png")
    clock.bar.close()
    summary = {
        "config": asdict(cfg),
        "steps": {s: cfg.steps_of(s) for s in TRAINING_STAGES},
        "lr": {s: cfg.lr_of(s) for s in TRAINING_STAGES},
        "timings": clock.timings,
        "total_wall_s": round(time.perf_counter() - start_wall, 2),
        "total_cpu_s": round(time.process_time() - start_cpu, 2),
        "torch_threads": torch.get_num_threads(),
        "checkpoints": {k: str(v) for k, v in ckpt.items()},
        "pipeline": str(pipe_root),
        "glb": str(glb),
        "picture": str(picture),
        "prompt_view": prompt_view,
        "generation": {"tokens": info["tokens"], "fallbacks": info["fallbacks"], "mesh": info["mesh"],
                       "timings_s": info["timings_s"]},
        **metrics,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
