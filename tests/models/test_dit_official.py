"""Flow DiTs against the official release: parameter counts and state-dict names/shapes at the paper
configs (meta device), and the official forward oracles (tiny configs, fp32) to 1e-5."""

from __future__ import annotations

import functools
import json

import pytest
import torch
from safetensors.torch import load_file

from trellis2.models import build, load_model
from trellis2.sparse import SparseTensor

PAPER = {
    # model name -> (official state-dict entry, exact parameter count)
    "ss_flow": ("ss_flow_img_dit_1_3B_64_bf16:denoiser:SparseStructureFlowModel", 1_292_179_976),
    "shape_flow": ("slat_flow_img2shape_dit_1_3B_512_bf16:denoiser:ElasticSLatFlowModel", 1_292_253_728),
    "material_flow": ("slat_flow_imgshape2tex_dit_1_3B_512_bf16:denoiser:ElasticSLatFlowModel", 1_292_302_880),
}


@functools.lru_cache(maxsize=None)  # one meta build per model for the two tests below
def _meta_paper(name: str) -> torch.nn.Module:
    with torch.device("meta"):
        return build(name, preset="paper")


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_parameter_count(name):
    n = sum(p.numel() for p in _meta_paper(name).parameters())
    print(f"{name} paper parameters: {n:,}")
    assert n == PAPER[name][1]


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_state_dict_matches_release(name, design_dir):
    entry = json.loads((design_dir / "official-state-dicts.json").read_text())[PAPER[name][0]]
    assert entry["num_params"] == PAPER[name][1]
    ours = {k: list(v.shape) for k, v in _meta_paper(name).state_dict().items()}
    theirs = {k: list(v) for k, v in entry["state_dict"].items()} if isinstance(entry["state_dict"], dict) \
        else {k: list(v) for k, v in entry["state_dict"]}
    assert sorted(set(ours) ^ set(theirs)) == []
    assert list(ours) == list(theirs)  # same order, too
    assert ours == theirs


ORACLES = ("ss_flow", "shape_flow", "tex_flow")


def _oracle(design_dir, name):
    root = design_dir / "official-forward"
    if not (root / f"{name}.safetensors").is_file():
        pytest.skip(f"oracle {name} not found in {root}")
    return json.loads((root / f"{name}.json").read_text()), load_file(str(root / f"{name}.safetensors"))


@pytest.mark.parametrize("name", ORACLES)
def test_official_oracle(name, design_dir, one_torch_thread):
    meta, st = _oracle(design_dir, name)
    model = load_model({"name": meta["class"], "args": meta["args"]}).eval()
    state = {k[len("state_dict."):]: v for k, v in st.items() if k.startswith("state_dict.")}
    assert list(model.state_dict()) == meta["state_dict_keys"]
    assert sum(p.numel() for p in model.parameters()) == meta["num_params"]
    if "rope_phases" in state:  # the persistent buffer equals ours before loading
        assert model.rope_phases.dtype == torch.complex64
        assert torch.allclose(model.rope_phases, state["rope_phases"], atol=1e-6)
    model.load_state_dict(state, strict=True)
    taps = {}
    for tap in ("t_embedder", "adaLN_modulation", "input_layer"):
        getattr(model, tap).register_forward_hook(lambda m, i, o, tap=tap: taps.__setitem__(tap, o))
    for i, block in enumerate(model.blocks):
        block.register_forward_hook(lambda m, inp, o, i=i: taps.__setitem__(f"blocks.{i}", o))
    with torch.no_grad():
        if name == "ss_flow":
            out = model(st["input.x"], st["input.t"], st["input.cond"])
        else:
            x = SparseTensor(st["input.feats"], st["input.coords"])
            cc = SparseTensor(st["input.concat_cond"], st["input.coords"]) if "input.concat_cond" in st else None
            y = model(x, st["input.t"], st["input.cond"], concat_cond=cc)
            assert torch.equal(y.coords, st["output.coords"])
            out = y.feats
    for tap, value in taps.items():
        if f"tap.{tap}" in st:
            d = (value - st[f"tap.{tap}"]).abs().max().item()
            assert d <= 1e-5, f"{name}: tap {tap} differs by {d}"
    diff = (out - st["output"]).abs().max().item()
    print(f"{name} oracle max |diff| = {diff:.3g}")
    assert out.shape == st["output"].shape
    assert diff <= 1e-5


def test_official_builder_refuses_unsupported_args(design_dir):
    meta, _ = _oracle(design_dir, "shape_flow")
    with pytest.raises(ValueError, match="pe_mode"):
        load_model({"name": "ElasticSLatFlowModel", "args": {**meta["args"], "pe_mode": "ape"}})
    with pytest.raises(ValueError, match="unsupported official args"):
        load_model({"name": "ElasticSLatFlowModel", "args": {**meta["args"], "window_size": 8}})
