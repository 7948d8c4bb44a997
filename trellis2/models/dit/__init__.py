"""Flow DiTs: the dense sparse-structure flow (``ss_flow``) and the sparse structured-latent flows
(``shape_flow``, ``material_flow``), their shared blocks, elastic activation memory and the official
builders. Importing this package registers the models and the official builders."""

from trellis2.models.dit.base import FlowDiT
from trellis2.models.dit.blocks import DiTBlock, TokenBatch
from trellis2.models.dit.elastic import (LinearMemoryController, SavedTensorMeter, checkpoint_blocks_for_ratio,
                                         ratio_of_checkpoint_blocks)
from trellis2.models.dit.embed import TimestepEmbedder, apply_rope, rope_phases, timestep_sinusoid
from trellis2.models.dit.slat_flow import SLatFlowDiT
from trellis2.models.dit.ss_flow import SSFlowDiT
from trellis2.models.dit import official  # noqa: F401  (registers the official builders)

__all__ = ["FlowDiT", "DiTBlock", "TokenBatch", "LinearMemoryController", "SavedTensorMeter",
           "checkpoint_blocks_for_ratio", "ratio_of_checkpoint_blocks", "TimestepEmbedder", "apply_rope",
           "rope_phases", "timestep_sinusoid", "SLatFlowDiT", "SSFlowDiT"]
