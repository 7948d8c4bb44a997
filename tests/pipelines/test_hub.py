"""Hugging Face repo ids as pipeline folders: found in a cache laid out as huggingface_hub leaves it (refs/main →
snapshots/<commit>), the cache chosen by HF_HUB_CACHE / HF_HOME / the home default, a clear error naming where it
looked when absent, and a local folder always winning over a repo id."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from trellis2.pipelines.hub import (PretrainedNotFoundError, cached_snapshot, hf_hub_cache, is_repo_id,
                                   resolve_pretrained)
from trellis2.pipelines.spec import read_pipeline_spec, read_texturing_spec

REPO = "microsoft/TRELLIS.2-4B"
COMMIT = "0123456789abcdef0123456789abcdef01234567"  # the make_hf_cache fixture's default


def test_cache_location_follows_the_hugging_face_variables(monkeypatch, tmp_path):
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.delenv("HF_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert hf_hub_cache() == tmp_path / "home" / ".cache" / "huggingface" / "hub"
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    assert hf_hub_cache() == tmp_path / "hf" / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    assert hf_hub_cache() == tmp_path / "hub"  # HF_HUB_CACHE wins over HF_HOME


def test_repo_id_spelling():
    assert is_repo_id(REPO) and is_repo_id("JeffreyXiang/TRELLIS-image-large")
    for not_id in ("tiny_pipeline", "./a/b", "/abs/path", "a/b/c", "../x", "a/..", "a/"):
        assert not is_repo_id(not_id), not_id


def test_repo_id_resolves_to_the_refs_main_snapshot(monkeypatch, tmp_path, tiny_pipeline_dir, make_hf_cache):
    cache = tmp_path / "hub"
    snapshot = make_hf_cache(cache, tiny_pipeline_dir)
    # an older snapshot next to it must not be picked: refs/main names the revision
    shutil.copytree(tiny_pipeline_dir, snapshot.parent / ("f" * 40))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)
    assert resolve_pretrained(REPO) == snapshot
    assert cached_snapshot(REPO, revision="f" * 40) == snapshot.parent / ("f" * 40)
    spec = read_pipeline_spec(REPO)
    assert spec.root == snapshot
    assert spec.model_path("shape_slat_decoder").parent == snapshot / "ckpts"
    assert read_texturing_spec(REPO).root == snapshot


def test_absent_repo_id_names_where_it_looked(monkeypatch, tmp_path):
    cache = tmp_path / "empty_hub"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(PretrainedNotFoundError) as err:
        read_pipeline_spec(REPO)
    msg = str(err.value)
    print(msg)
    assert str(cache) in msg and "models--microsoft--TRELLIS.2-4B" in msg and "huggingface-cli download" in msg
    assert isinstance(err.value, FileNotFoundError)


def test_ref_naming_a_missing_snapshot_is_reported(monkeypatch, tmp_path, tiny_pipeline_dir, make_hf_cache):
    cache = tmp_path / "hub"
    snapshot = make_hf_cache(cache, tiny_pipeline_dir)
    shutil.rmtree(snapshot)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(PretrainedNotFoundError, match=COMMIT):
        resolve_pretrained(REPO)


def test_local_folder_wins_over_the_cache(monkeypatch, tmp_path, tiny_pipeline_dir, make_hf_cache):
    cache = tmp_path / "hub"
    make_hf_cache(cache, tiny_pipeline_dir)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    local = tmp_path / "work"
    shutil.copytree(tiny_pipeline_dir, local / "microsoft" / "TRELLIS.2-4B")
    monkeypatch.chdir(local)
    assert read_pipeline_spec(REPO).root == Path(REPO)


def test_other_repo_checkpoint_entry_falls_back_to_its_cached_snapshot(monkeypatch, tmp_path, tiny_pipeline_dir,
                                                                        make_hf_cache):
    """The release's SS decoder entry names a checkpoint of another repo (TRELLIS v1): with that repo cached
    and the file absent from the folder, the entry resolves into that repo's snapshot."""
    cache = tmp_path / "hub"
    snapshot = make_hf_cache(cache, tiny_pipeline_dir)
    other = cache / "models--microsoft--TRELLIS-image-large" / "snapshots" / COMMIT / "ckpts"
    other.mkdir(parents=True)
    (cache / "models--microsoft--TRELLIS-image-large" / "refs").mkdir()
    (cache / "models--microsoft--TRELLIS-image-large" / "refs" / "main").write_text(COMMIT)
    args_file = snapshot / "pipeline.json"
    data = json.loads(args_file.read_text())
    entry = Path(data["args"]["models"]["sparse_structure_decoder"])
    for suffix in (".json", ".safetensors"):
        shutil.move(snapshot / entry.with_suffix(suffix), other / ("ss_dec" + suffix))
    data["args"]["models"]["sparse_structure_decoder"] = "microsoft/TRELLIS-image-large/ckpts/ss_dec"
    args_file.write_text(json.dumps(data))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)
    assert read_pipeline_spec(REPO).model_path("sparse_structure_decoder") == other / "ss_dec"
