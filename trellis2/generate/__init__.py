"""``python -m trellis2.generate image=PATH|DIR pipeline=DIR output=DIR [type=1024_cascade seed=0 ...]``, or
``python -m trellis2.generate mesh=PATH image=PATH pipeline=DIR output=DIR [resolution=1024 seed=0 ...]``.

Composes ``conf/generate.yaml`` (shipped inside the package as ``trellis2/conf``) with Hydra, checks every
setting (a misspelled key, ``texture_size`` not a power of two, ``steps=0``, ``device=cuda`` without CUDA:
one line naming the setting, status 2, before any model loads), loads the pipeline folder once
(:meth:`trellis2.pipelines.ImageTo3DPipeline.from_pretrained`) and generates every image:
``<output>/<name>.glb`` (textured PBR), ``<name>.png`` (4 views: shaded and normals), ``<name>_input.png``
(the preprocessed conditioning image) and ``<name>.json`` (parameters, token counts, timings per stage).
``<name>`` is the image's file stem; images that share a stem (``x.png``, ``x.webp``) get ``<stem>_<suffix>``
(``x_png``, ``x_webp``) so no result replaces another. A run whose outputs would overwrite one of its inputs
(``output=`` the image folder, where the preview ``photo.png`` is the input ``photo.png``) is refused before
any work (status 2): choose another output folder. An unreadable image or a failed generation is reported
for that image (``<name>.json`` with ``"status": "failed"`` and the error) and the others still run.

With ``mesh=PATH`` it textures that mesh after the one image ``image=PATH`` instead
(:class:`trellis2.pipelines.TexturingPipeline` over the folder's ``texturing_pipeline.json`` or
``texturing_pipeline.yaml``): ``<output>/<mesh name>.glb`` keeps the mesh's geometry and UVs with baked PBR
textures, beside ``<mesh name>.png`` (4 views of the GLB, each framed on the object),
``<mesh name>_input.png`` and ``<mesh name>.json``; only the ``tex_slat`` sampler applies.

Several views of one object: ``image=[a.png,b.png]`` (one object, outputs named after ``a.png``), or
``image=DIR multi_image.per_folder=true`` (each subfolder of ``DIR`` is one object, its images the views,
outputs named after the subfolder); texturing takes such a list too. ``multi_image.mode=stochastic`` (the
default: one view per sampler step, in turn) or ``multidiffusion`` (the mean of the views' velocities) applies
to every stage, ``multi_image.sparse_structure=...`` / ``shape_slat`` / ``tex_slat`` to one.

Exit status: 0 all images done; 1 at least one generation failed (texturing: the run failed); 2 bad
configuration, pipeline or input file, in both modes (a missing model file names the file and where to put
it; a bad setting, mesh or image is one line naming it and the problem; in a folder of images an unreadable
one makes the status 2 after the others ran).
"""

from pathlib import Path

__all__ = ["CONFIG_DIR"]

# the Hydra config tree (conf/generate.yaml), shipped inside the package
CONFIG_DIR = Path(__file__).resolve().parent.parent / "conf"
