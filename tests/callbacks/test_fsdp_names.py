"""The FSDP parameter names the callbacks see (trellis2.callbacks.fsdp)."""

from __future__ import annotations

from trellis2.callbacks.fsdp import clean_name


def test_wrapper_segments_are_dropped_from_names():
    assert clean_name("model._fsdp_wrapped_module.blocks.0._checkpoint_wrapped_module.mlp.mlp.0.weight") == \
        "model.blocks.0.mlp.mlp.0.weight"
    assert clean_name("model.blocks.0.mlp.mlp.0.weight") == "model.blocks.0.mlp.mlp.0.weight"
