"""trellis2.data: dataset preparation (raw assets → webdataset shards), synthetic PBR assets, and the
Lightning DataModules registered in ``DATAMODULES`` (``ovoxel`` and ``latent`` in
:mod:`trellis2.data.datamodules` and :mod:`trellis2.data.latents`, ``occupancy``, ``occupancy_views``).

    python -m trellis2.data.synthetic --out data/synthetic --num 16
    python -m trellis2.data.prepare inputs=[data/synthetic] output=data/shards resolutions=[256]

Import the submodules by name. This package imports none of them, so data preparation and the tools that
read shards do not load Lightning (the registry imports the data modules on first lookup).
"""
