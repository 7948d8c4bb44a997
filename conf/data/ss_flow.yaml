# SS-flow data (trellis2.data.occupancy_views.OccupancyViewDataModule): each sample's O-Voxel at `resolution` becomes a
# grid³ occupancy, unique(coords // (resolution / grid)) (official: the 1024 shape-latent coords, 64³),
# plus one prompt view (uniformly random in training), official crop: alpha > 0 bbox, square, LANCZOS to
# image_size, premultiplied. Make the shards (with views) with
#   python -m trellis2.data.prepare inputs=[<meshes>] output=data/shards resolutions=[1024] num_views=16
name: occupancy_views
path: ${oc.select:paths.data_dir,data}/shards
datasets: null            # or a mixture: [{path: ..., weight: 2.0}, {path: ..., weight: 1.0}] (then path: null)
resolution: 1024          # the stored O-Voxel resolution to read (a multiple of grid)
grid: 64                  # the SS VAE's input grid
image_size: 512           # the conditioner's input (DINOv3 at 512 px: 1029 tokens)
batch_size: 2             # micro-batch; official 8 per GPU in 4 splits (see accumulate_grad_batches)
min_score: null           # official: aesthetic_score >= 4.5
max_sample_voxels: null
num_workers: 4
shuffle_buffer: 16
seed: 0
batches_per_epoch: null
train_split: train
val_split: val
pin_memory: false
persistent_workers: false
multiprocessing_context: null
synthetic: null
