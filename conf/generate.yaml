# python -m trellis2.generate image=PATH|DIR pipeline=DIR output=DIR [key=value ...]
# Image → textured 3D: writes <name>.glb, <name>.png (4 views, shaded and normals), <name>_input.png (the
# preprocessed conditioning image) and <name>.json per image; <name> is the file's stem, <stem>_<suffix> for
# images sharing a stem (x.png, x.webp → x_png, x_webp). Outputs never overwrite an input: such a run is refused.
# python -m trellis2.generate mesh=PATH image=PATH pipeline=DIR output=DIR [key=value ...]
# Mesh + image → the mesh with baked PBR textures (texturing_pipeline.json|yaml of the folder): <mesh name>.glb,
# .png, _input.png and .json.
# Every setting is checked before any model loads (a bad one: one line naming it, exit status 2).
# Several views of one object: image=[a.png,b.png] (outputs named after a.png), or image=DIR
# multi_image.per_folder=true (each subfolder of DIR is one object, its images the views; outputs named after it).
# `null` means: the pipeline folder's own value (pipeline.json / pipeline.yaml), else the code's default
# (the official release values, trellis2/pipelines/release.py).
image: ???                 # an image file, a folder of images (png, jpg, jpeg, webp, bmp, tif, tiff), or a list
                           # [a.png,b.png] of views of one object (texturing: a file or such a list)
mesh: null                 # texturing: the mesh file to texture after `image` (glb, gltf, obj, ply, stl, off)
pipeline: ???              # a pipeline folder: official layout (pipeline.json + ckpts/) or trellis2's own
output: outputs/generate   # the output folder
type: null                 # 512 | 1024 | 1024_cascade | 1536_cascade (null: the pipeline's default_pipeline_type)
resolution: null           # texturing: the mesh's O-Voxel resolution (null: the texturing pipeline's, else 1024)
seed: 0
device: auto               # auto (cuda when available) | cpu | cuda | cuda:N
low_vram: null             # on CUDA: each model on the GPU only for its stage (null: the pipeline's low_vram)
precision: fp32            # fp32 | bf16 (autocast on CUDA)
background_remover: null   # null: the pipeline's rembg_model; none | rembg | birefnet, or {name: ..., model: PATH}
samplers:                  # per-stage overrides of the sampler (null: the pipeline's, else the official value;
                           # texturing: tex_slat only)
  sparse_structure: &sampler
    name: null             # a FLOW_SAMPLERS name (euler, heun) or an official sampler class
    sigma_min: null
    steps: null
    guidance_strength: null
    guidance_rescale: null
    guidance_interval: null
    rescale_t: null
  shape_slat: *sampler
  tex_slat: *sampler
multi_image:               # how several views of one object condition each flow stage
  mode: null               # every stage: stochastic (one view per sampler step, in turn) | multidiffusion (the
                           # mean of the views' velocities, one batched pass); null: stochastic
  sparse_structure: null   # per-stage mode (null: `mode`); texturing: tex_slat only
  shape_slat: null
  tex_slat: null
  per_folder: false        # image=DIR: each subfolder is one object, its images the views
lora_scale:                # per-stage scale of the pipeline's LoRA adapters (pipeline.yaml `adapters`), a number
  sparse_structure: null   # >= 0 multiplying alpha/r: 0 = the base models exactly; null: the adapter entry's
  shape_slat: null         # scale (default 1); a stage without adapters is refused (texturing: tex_slat only)
  tex_slat: null
max_num_tokens: null       # the 1536 cascade's token cap (null: 49152)
ss_fallback_topk: null     # occupancy cells kept when none is > 0 (null: 64)
decimation_target: null    # GLB face budget (null: 1,000,000; texturing keeps the mesh's faces)
texture_size: null         # baked texture side, a power of two (null: 4096; texturing: 2048 per mesh part)
preview: true              # write <name>.png
preview_resolution: 512    # side of each of the 8 preview tiles
threads: null              # torch CPU threads (null: torch's default)
progress: true

defaults:
  - _self_
  - override hydra/job_logging: stdout   # the console handler only (below)
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: generate           # not the entry module's name (__main__)
    chdir: false
  # console only (stderr, warnings and errors): no generate.log beside the user's files
  job_logging:
    formatters:
      simple:
        format: '[%(levelname)s] %(name)s: %(message)s'
    handlers:
      console:
        stream: ext://sys.stderr
    root:
      level: WARNING
