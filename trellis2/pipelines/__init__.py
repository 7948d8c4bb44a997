"""trellis2.pipelines — generation entry points (layer 4): the image → textured 3D pipeline, the mesh + image
→ textured mesh pipeline, their folder layouts (official release and trellis2's own), background removers
(registry ``BACKGROUND_REMOVERS``) and the tiny random pipeline for tests and demos."""

from trellis2.pipelines.background import (BackgroundRemover, BiRefNetRemover, ModelFileNotFoundError,
                                           NoBackgroundRemoval, RembgRemover, build_background_remover)
from trellis2.pipelines.hub import PretrainedNotFoundError, hf_hub_cache
from trellis2.pipelines.image_to_3d import (GenerationError, GenerationResult, ImageTo3DPipeline,
                                           Trellis2ImageTo3DPipeline, requantize_coords)
from trellis2.pipelines.preprocess import ImageReadError, preprocess_image, read_image
from trellis2.pipelines.release import MODEL_KEYS, PAPER_MODEL_CONFIGS, PIPELINE_TYPES, paper_pipeline_args
from trellis2.pipelines.spec import (PipelineConfigError, PipelineSpec, SamplerSpec, read_pipeline_spec,
                                     read_texturing_spec)
from trellis2.pipelines.texturing import (TexturedPart, TexturingMesh, TexturingPipeline, TexturingResult,
                                          load_texturing_mesh)

__all__ = [
    "BackgroundRemover", "BiRefNetRemover", "ModelFileNotFoundError", "NoBackgroundRemoval", "RembgRemover",
    "build_background_remover", "GenerationError", "GenerationResult", "ImageTo3DPipeline", "Trellis2ImageTo3DPipeline",
    "requantize_coords", "PretrainedNotFoundError", "hf_hub_cache",
    "ImageReadError", "preprocess_image", "read_image", "MODEL_KEYS", "PAPER_MODEL_CONFIGS", "PIPELINE_TYPES",
    "paper_pipeline_args", "PipelineConfigError", "PipelineSpec", "SamplerSpec", "read_pipeline_spec",
    "read_texturing_spec", "TexturedPart", "TexturingMesh", "TexturingPipeline", "TexturingResult",
    "load_texturing_mesh",
]
