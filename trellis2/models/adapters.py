"""LoRA adapters through ``peft``: putting them on a model, the hash of the base weights they belong to, their
files (PEFT's own format) and merging them into full weights.

* :func:`add_lora` checks that every target (:mod:`trellis2.models.finetune`) names linear layers of the model,
  then injects peft's LoRA layers (``inject_adapter_in_model``: A random, B zero, so the model's output is
  unchanged until the adapters train) and keeps their parameters in fp32.
* :func:`base_hash` identifies the base weights (parameter names, dtypes, shapes and bytes): a checkpoint of a
  LoRA run records it, a resume and a merge check it.
* Adapter files, one folder per exported module, ``<dir>/adapters/<module>/``: ``adapter_config.json`` (peft's
  ``LoraConfig``) and ``adapter_model.safetensors`` with the keys ``PeftModel.save_pretrained`` writes, so
  ``PeftModel.from_pretrained(<the base module>, <folder>)`` loads them. The safetensors header holds
  ``trellis2`` metadata (JSON): stage, module, base hash, rank, alpha, dropout, targets, steps, weights (ema/raw).
* :func:`export_adapters` writes them from any checkpoint of a LoRA run (its EMA weights by default);
  :func:`merge_adapter` adds them to base weights and writes ``<out>.json`` + ``<out>.safetensors`` in the
  base's own layout (a trellis2 export or an official checkpoint).
* :func:`load_adapter` puts an adapter folder on a loaded base model for inference (peft's LoRA layers, not
  merged); :func:`set_adapter_scale` multiplies its ``alpha / r`` by a scale (0 switches the adapter layers
  off: the module then computes exactly what the base does), :func:`has_adapter` / :func:`adapter_scale` ask.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Union

import torch
from peft import (LoraConfig, PeftModel, get_peft_model_state_dict, inject_adapter_in_model,
                  set_peft_model_state_dict)
from peft.tuners.lora import LoraLayer
from peft.utils import CONFIG_NAME, SAFETENSORS_WEIGHTS_NAME
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from trellis2.models.finetune import LORA_TARGETS, FinetuneError
from trellis2.models.loading import load_model
from trellis2.models.weights import (
    ADAPTERS_META_KEY,
    CHECKPOINT_META_KEY,
    EMA_STATE_KEY,
    SHARDED_META_FILE,
    normal_permissions,
    read_checkpoint,
    read_state_dict,
)

__all__ = [
    "ADAPTER_NAME",
    "ADAPTERS_DIR",
    "METADATA_KEY",
    "lora_config",
    "target_matches",
    "linear_layer_names",
    "check_targets",
    "base_hash",
    "add_lora",
    "checkpoint_adapters",
    "is_adapter_checkpoint",
    "check_resume",
    "write_adapter",
    "read_adapter_metadata",
    "export_adapters",
    "merge_adapter",
    "load_adapter",
    "has_adapter",
    "set_adapter_scale",
    "adapter_scale",
]

ADAPTER_NAME = "default"  # peft's adapter name inside the model
ADAPTERS_DIR = "adapters"  # <run dir or export dir>/adapters/<module>/
METADATA_KEY = "trellis2"  # the safetensors header entry with the run's metadata (JSON)
_FILE_PREFIX = "base_model.model."  # what PeftModel puts before the wrapped module's keys in its files


def lora_config(spec: Mapping[str, Any]) -> LoraConfig:
    """peft's ``LoraConfig`` of a checked ``finetune=lora`` spec (:func:`trellis2.models.finetune.check_finetune`)."""
    return LoraConfig(r=int(spec["rank"]), lora_alpha=spec["alpha"], lora_dropout=float(spec["dropout"]),
                      target_modules=list(spec["targets"]), bias="none", init_lora_weights=True)


def _matches(name: str, target: str) -> bool:
    return name == target or name.endswith("." + target)


def target_matches(module: nn.Module, targets: Iterable[str]) -> dict[str, list[str]]:
    """``{target: the names of the linear layers of module it matches}``."""
    linear = [n for n, m in module.named_modules() if isinstance(m, nn.Linear)]
    return {t: [n for n in linear if _matches(n, t)] for t in targets}


def linear_layer_names(module: nn.Module) -> list[str]:
    """The linear layers of ``module``, block indices as ``*`` (``blocks.*.self_attn.to_qkv``), in order."""
    names: list[str] = []
    for name, m in module.named_modules():
        if isinstance(m, nn.Linear):
            pattern = re.sub(r"(^|\.)\d+(?=\.)", r"\1*", name)
            if pattern not in names:
                names.append(pattern)
    return names


def check_targets(module: nn.Module, targets: Iterable[str], what: str = "model") -> dict[str, list[str]]:
    """:func:`target_matches`, or :class:`FinetuneError` naming a target that matches nothing, the targets that
    would match and the module's linear layers."""
    matches = target_matches(module, targets)
    empty = [t for t, names in matches.items() if not names]
    if empty:
        present = [t for t in LORA_TARGETS if target_matches(module, [t])[t]]
        raise FinetuneError(
            f"target {empty[0]!r} matches no linear layer of {what} (a {type(module).__name__}); targets that match "
            f"it: {', '.join(present) or 'none (finetune=lora needs the flow DiTs)'}; its linear layers: "
            f"{', '.join(linear_layer_names(module)) or 'none'}")
    return matches


def base_hash(module: nn.Module) -> str:
    """A hash of ``module``'s parameters (names, dtypes, shapes, bytes): which base weights adapters belong to."""
    digest = hashlib.blake2b(digest_size=16)
    for name, param in sorted(module.named_parameters(), key=lambda item: item[0]):
        tensor = param.detach().to("cpu").contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def add_lora(module: nn.Module, spec: Mapping[str, Any], what: str = "model") -> dict[str, str]:
    """Inject LoRA adapters (``spec``: a checked ``finetune=lora`` config) into ``module`` in place; its other
    parameters are frozen, the adapters' kept in fp32. Returns ``{parameter name in module: key in the adapter
    file}`` (the adapter parameters, in the keys of :func:`write_adapter`)."""
    check_targets(module, spec["targets"], what)
    inject_adapter_in_model(lora_config(spec), module, adapter_name=ADAPTER_NAME)
    by_address = {p.data_ptr(): n for n, p in module.named_parameters()}
    file_state = get_peft_model_state_dict(module, adapter_name=ADAPTER_NAME)
    keys = {by_address[t.data_ptr()]: _FILE_PREFIX + k for k, t in file_state.items()}
    params = dict(module.named_parameters())
    module.requires_grad_(False)
    for name in keys:
        param = params[name]
        if param.dtype != torch.float32:
            param.data = param.data.float()
        param.requires_grad_(True)
    return keys


# --- checkpoints -------------------------------------------------------------------------------------
def checkpoint_adapters(checkpoint: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{export name: entry}`` of a checkpoint of a LoRA run (``{}`` for any other): the entry holds
    ``prefix``, ``keys`` ({system state-dict key: adapter file key}), ``base_hash``, ``stage`` and the spec."""
    return dict((checkpoint.get(CHECKPOINT_META_KEY) or {}).get(ADAPTERS_META_KEY) or {})


def is_adapter_checkpoint(path: Union[str, Path]) -> bool:
    """Whether the Lightning checkpoint at ``path`` (a file or a sharded directory) is one of a LoRA run; reads
    its metadata only (the tensors are memory-mapped, not loaded)."""
    path = Path(path)
    source = path / SHARDED_META_FILE if path.is_dir() else path
    if not source.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    obj = torch.load(source, map_location="cpu", weights_only=True, mmap=not path.is_dir())
    return isinstance(obj, dict) and bool(checkpoint_adapters(obj))


def check_resume(saved: Mapping[str, Mapping[str, Any]], current: Mapping[str, Mapping[str, Any]],
                 state_dict: Optional[Mapping[str, Any]] = None) -> None:
    """Whether a run with adapters ``current`` can resume a checkpoint with ``saved`` (and, when given, its
    ``state_dict``): the same modules with adapters, on the same base weights, with the same adapter tensors;
    :class:`FinetuneError` otherwise."""
    if set(saved) != set(current):
        have = lambda entries: f"adapters on {sorted(entries)}" if entries else "no adapters"  # noqa: E731
        raise FinetuneError(f"resume: the checkpoint holds {have(saved)}, this run has {have(current)} "
                            "(keep the finetune settings of the run you resume)")
    for name, entry in current.items():
        old = saved[name]
        if old["base_hash"] != entry["base_hash"]:
            raise FinetuneError(
                f"resume: the checkpoint's adapters of `{name}` were trained on other base weights (hash "
                f"{old['base_hash']}) than this run's (hash {entry['base_hash']}); resume with the same init_from")
        if set(old["keys"]) != set(entry["keys"]):
            raise FinetuneError(f"resume: the checkpoint's adapters of `{name}` (rank {old.get('rank')}, targets "
                                f"{old.get('targets')}) are not this run's (rank {entry['rank']}, targets "
                                f"{entry['targets']}); keep the finetune settings of the run you resume")
    if state_dict is not None:
        expected = {k for entry in current.values() for k in entry["keys"]}
        missing, extra = sorted(expected - set(state_dict)), sorted(set(state_dict) - expected)
        if missing or extra:
            raise FinetuneError(f"resume: the checkpoint's tensors are not this run's adapters ({len(missing)} "
                                f"missing, e.g. {missing[:3]}; {len(extra)} others, e.g. {extra[:3]})")


# --- files -------------------------------------------------------------------------------------------
def write_adapter(out_dir: Union[str, Path], state: Mapping[str, torch.Tensor], spec: Mapping[str, Any],
                  metadata: Mapping[str, Any]) -> list[Path]:
    """``adapter_config.json`` + ``adapter_model.safetensors`` (``state``: adapter file keys → tensors, kept
    fp32) in ``out_dir``, ``metadata`` in the safetensors header."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lora_config(spec).save_pretrained(str(out_dir))
    config = out_dir / CONFIG_NAME  # peft keeps target_modules as a set: sorted, the file is the same every time
    fields = json.loads(config.read_text())
    if isinstance(fields.get("target_modules"), list):
        fields["target_modules"] = sorted(fields["target_modules"])
    config.write_text(json.dumps(fields, indent=2, sort_keys=True) + "\n")
    weights = out_dir / SAFETENSORS_WEIGHTS_NAME
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in state.items()}
    save_file(tensors, str(weights), metadata={"format": "pt", METADATA_KEY: json.dumps(dict(metadata), sort_keys=True)})
    normal_permissions(weights)
    return [config, weights]


def read_adapter_metadata(adapter_dir: Union[str, Path]) -> dict[str, Any]:
    """The ``trellis2`` metadata of an adapter folder (``{}`` for adapter files written elsewhere)."""
    weights = Path(adapter_dir) / SAFETENSORS_WEIGHTS_NAME
    if not weights.is_file():
        raise FileNotFoundError(f"no {SAFETENSORS_WEIGHTS_NAME} in {adapter_dir} (an adapter folder holds it and "
                                f"{CONFIG_NAME})")
    with safe_open(str(weights), framework="pt") as f:
        header = f.metadata() or {}
    return json.loads(header[METADATA_KEY]) if METADATA_KEY in header else {}


def export_adapters(checkpoint_path: Union[str, Path], out_dir: Union[str, Path], *, use_ema: bool = True,
                    modules: Optional[list[str]] = None) -> list[Path]:
    """Write ``<out_dir>/adapters/<module>/`` (:func:`write_adapter`) for each module with adapters of a
    checkpoint of a LoRA run (the EMA weights when ``use_ema``)."""
    checkpoint_path = Path(checkpoint_path)
    checkpoint = read_checkpoint(checkpoint_path)
    saved = checkpoint_adapters(checkpoint)
    if not saved:
        raise ValueError(f"{checkpoint_path} holds no LoRA adapters (it was not trained with finetune=lora)")
    names = list(saved) if modules is None else modules
    unknown = [n for n in names if n not in saved]
    if unknown:
        raise KeyError(f"modules {unknown} have no adapters in this checkpoint; it has adapters on {sorted(saved)}")
    ema = checkpoint.get(EMA_STATE_KEY) if use_ema else None
    if use_ema and not ema:
        raise ValueError(f"{checkpoint_path} holds no EMA weights (trained without the ema callback); pass "
                         "use_ema=False (--raw) to export the raw adapters")
    tensors = {**checkpoint["state_dict"], **(ema or {})}
    written: list[Path] = []
    for name in names:
        entry = saved[name]
        state = {file_key: tensors[key] for key, file_key in entry["keys"].items()}
        metadata = {"stage": entry.get("stage"), "module": name, "base_hash": entry["base_hash"],
                    "rank": entry["rank"], "alpha": entry["alpha"], "dropout": entry["dropout"],
                    "targets": list(entry["targets"]), "steps": int(checkpoint.get("global_step", 0)),
                    "weights": "ema" if ema else "raw", "source": checkpoint_path.name}
        written += write_adapter(Path(out_dir) / ADAPTERS_DIR / name, state, entry, metadata)
    return written


def _stem(path: Path) -> Path:
    return path.with_suffix("") if path.suffix in (".json", ".safetensors") else path


def merge_adapter(base: Union[str, Path], adapter_dir: Union[str, Path], out: Union[str, Path], *,
                  check_base: bool = True) -> list[Path]:
    """Full weights: the base ``<base>.json`` + ``<base>.safetensors`` (a trellis2 export or an official
    checkpoint) with the adapters of ``adapter_dir`` merged in, written as ``<out>.json`` (the base's) and
    ``<out>.safetensors`` (the base's keys and dtypes). With ``check_base`` the base must hash as the adapters'
    metadata records (:class:`FinetuneError` otherwise)."""
    base_stem, out_stem = _stem(Path(base)), _stem(Path(out))
    base_config, base_weights = base_stem.with_suffix(".json"), base_stem.with_suffix(".safetensors")
    model = load_model(base_weights, what="base model")
    recorded = read_adapter_metadata(adapter_dir).get("base_hash")
    if check_base and recorded and recorded != base_hash(model):
        raise FinetuneError(f"{adapter_dir} was trained on other base weights (hash {recorded}) than {base_weights} "
                            f"(hash {base_hash(model)})")
    merged = PeftModel.from_pretrained(model, str(adapter_dir)).merge_and_unload()
    merged_state = merged.state_dict()
    layout = read_state_dict(base_weights)
    with safe_open(str(base_weights), framework="pt") as f:
        header = dict(f.metadata() or {})
    state = {k: merged_state[k].detach().to(v.dtype).contiguous() for k, v in layout.items()}
    header["merged_adapter"] = json.dumps({"adapter": str(adapter_dir), **read_adapter_metadata(adapter_dir)},
                                          sort_keys=True)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    out_weights, out_config = out_stem.with_suffix(".safetensors"), out_stem.with_suffix(".json")
    save_file(state, str(out_weights), metadata=header)
    normal_permissions(out_weights)
    shutil.copyfile(base_config, out_config)
    return [out_config, out_weights]


# --- inference -----------------------------------------------------------------------------------------
def load_adapter(module: nn.Module, adapter_dir: Union[str, Path], *, check_base: bool = True,
                 what: str = "model") -> dict[str, Any]:
    """Put the adapters of ``adapter_dir`` on ``module`` (its base weights) in place, unmerged, at scale 1;
    returns their ``trellis2`` metadata. With ``check_base`` the module must hash as the metadata records
    (:class:`FinetuneError` otherwise; adapter files without that record are not checked)."""
    adapter_dir = Path(adapter_dir)
    metadata = read_adapter_metadata(adapter_dir)
    if not (adapter_dir / CONFIG_NAME).is_file():
        raise FileNotFoundError(f"no {CONFIG_NAME} in {adapter_dir} (an adapter folder holds it and "
                                f"{SAFETENSORS_WEIGHTS_NAME})")
    recorded = metadata.get("base_hash")
    if check_base and recorded:
        digest = base_hash(module)
        if recorded != digest:
            raise FinetuneError(f"{adapter_dir} was trained on other base weights (hash {recorded}) than {what} "
                                f"(hash {digest}); give the adapter the base it was trained on, or set "
                                "check_base: false in its entry")
    config = LoraConfig.from_pretrained(str(adapter_dir))
    check_targets(module, config.target_modules, what)
    inject_adapter_in_model(config, module, adapter_name=ADAPTER_NAME)
    state = {k[len(_FILE_PREFIX):] if k.startswith(_FILE_PREFIX) else k: v
             for k, v in load_file(str(adapter_dir / SAFETENSORS_WEIGHTS_NAME)).items()}
    result = set_peft_model_state_dict(module, state, adapter_name=ADAPTER_NAME)
    missing = [k for k in result.missing_keys if "lora_" in k]
    if missing or result.unexpected_keys:
        raise FinetuneError(f"{adapter_dir}: its tensors do not fit {what} ({len(missing)} adapter tensors missing, "
                            f"e.g. {missing[:3]}; {len(result.unexpected_keys)} unexpected, e.g. "
                            f"{list(result.unexpected_keys)[:3]})")
    module.requires_grad_(False)
    return metadata


def _lora_layers(module: nn.Module) -> list[LoraLayer]:
    return [m for m in module.modules() if isinstance(m, LoraLayer)]


def has_adapter(module: nn.Module) -> bool:
    """Whether ``module`` holds peft LoRA layers."""
    return bool(_lora_layers(module))


def set_adapter_scale(module: nn.Module, scale: float) -> None:
    """Scale every adapter of ``module``: ``scale · alpha / r`` (peft's ``set_scale``); at 0 the adapter
    layers are switched off, so the module computes its base output exactly (no added zeros)."""
    scale = float(scale)
    if not scale >= 0.0:
        raise ValueError(f"an adapter scale is a number >= 0, got {scale!r}")
    layers = _lora_layers(module)
    if not layers:
        raise ValueError(f"{type(module).__name__} holds no adapters")
    for layer in layers:
        layer.set_scale(ADAPTER_NAME, scale)
        layer.enable_adapters(scale != 0.0)
        layer.requires_grad_(False)


def adapter_scale(module: nn.Module) -> float:
    """The scale :func:`set_adapter_scale` gave ``module``'s adapters (1 after :func:`load_adapter`)."""
    layer = _lora_layers(module)[0]
    if layer.disable_adapters:
        return 0.0
    return float(layer.scaling[ADAPTER_NAME] * layer.r[ADAPTER_NAME] / layer.lora_alpha[ADAPTER_NAME])
