"""SC-VAE: the paper's Sparse Compression VAE (shape and material encoders/decoders).

Registered in :data:`trellis2.registry.MODELS` as ``scvae_encoder``, ``scvae_shape_decoder`` and
``scvae_material_decoder``; the paper-size, small and tiny configurations are conf/model_preset/scvae_*/{paper,small,tiny}.yaml (:func:`trellis2.models.build`).
"""

from ...registry import MODELS
from .blocks import SparseConvNeXtBlock3d, SparseResBlockC2S3d, SparseResBlockS2C3d
from .decoder import DecoderOutput, MaterialDecoder, SCVAEDecoder, ShapeDecoder, ShapeHeads, VoxelBudgetExceeded
from .encoder import EncoderOutput, SCVAEEncoder
from .features import (
    decode_material_features,
    encode_material_features,
    encode_shape_features,
)
from .guide import SubdivisionGuide
from .official import map_official_state_dict

MODELS.add("scvae_encoder", SCVAEEncoder)
MODELS.add("scvae_shape_decoder", ShapeDecoder)
MODELS.add("scvae_material_decoder", MaterialDecoder)
MODELS.add("scvae_decoder", SCVAEDecoder)

__all__ = [
    "SparseConvNeXtBlock3d",
    "SparseResBlockS2C3d",
    "SparseResBlockC2S3d",
    "SCVAEEncoder",
    "EncoderOutput",
    "SCVAEDecoder",
    "DecoderOutput",
    "ShapeDecoder",
    "ShapeHeads",
    "VoxelBudgetExceeded",
    "MaterialDecoder",
    "SubdivisionGuide",
    "encode_shape_features",
    "encode_material_features",
    "decode_material_features",
    "map_official_state_dict",
]
