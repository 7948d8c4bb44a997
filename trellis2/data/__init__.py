"""trellis2.data: dataset preparation (raw assets → webdataset shards), synthetic PBR assets, and the
Lightning DataModules registered in ``DATAMODULES`` (``ovoxel``, ``latent``).

    python -m trellis2.data.synthetic --out data/synthetic --num 16
    python -m trellis2.data.prepare inputs=[data/synthetic] output=data/shards resolutions=[256]
"""

from .datamodules import (
    MATERIAL_ATTRS,
    DatasetSpec,
    OVoxelDataModule,
    ShardDataModule,
)
from .filters import SampleFilter
from .latents import LatentDataModule
from .occupancy import OccupancyDataModule  # noqa: F401  (registers the `occupancy` data module)
from .occupancy_views import OccupancyViewDataModule  # noqa: F401  (registers `occupancy_views`)
from .shards import ShardWriter, list_shards, read_manifest, scan_shards
from .stream import ShardSource, ShardStream

__all__ = [
    "MATERIAL_ATTRS",
    "DatasetSpec",
    "LatentDataModule",
    "OVoxelDataModule",
    "ShardDataModule",
    "SampleFilter",
    "ShardWriter",
    "list_shards",
    "read_manifest",
    "scan_shards",
    "ShardSource",
    "ShardStream",
]
