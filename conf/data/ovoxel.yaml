# O-Voxel shards for the shape SC-VAE (trellis2.data.datamodules.OVoxelDataModule). Make the shards with
#   python -m trellis2.data.prepare inputs=[<meshes>] output=data/shards resolutions=[256]
name: ovoxel
path: ${oc.select:paths.data_dir,data}/shards
datasets: null            # or a mixture: [{path: ..., weight: 2.0}, {path: ..., weight: 1.0}] (then path: null)
resolution: 256
with_material: false
with_mesh: true           # normalised GT meshes for the render losses
max_voxels: 1000000       # voxel budget of one micro-batch
max_batch_size: null
min_voxels: null
max_sample_voxels: null   # drop (never crop) larger samples
max_faces: null
min_score: null
require_maps: []
num_workers: 2
shuffle_buffer: 16
seed: 0
batches_per_epoch: null   # default: one pass over the filtered train samples, divided over the ranks
train_split: train
val_split: val
pin_memory: false
persistent_workers: false
multiprocessing_context: null  # DataLoader worker start method: fork | spawn | forkserver (null: the platform's)
synthetic: null
