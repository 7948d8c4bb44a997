# Dense occupancy grids for the sparse-structure VAE (trellis2.data.occupancy.OccupancyDataModule): each sample's
# O-Voxel at `resolution` becomes a grid³ occupancy, unique(coords // (resolution / grid)).
# Official: the coords of the 1024 shape latent (1024 / 16 = 64). Make the shards with
#   python -m trellis2.data.prepare inputs=[<meshes>] output=data/shards resolutions=[256]
name: occupancy
path: ${oc.select:paths.data_dir,data}/shards
datasets: null            # or a mixture: [{path: ..., weight: 2.0}, {path: ..., weight: 1.0}] (then path: null)
resolution: 256           # the stored O-Voxel resolution to read (a multiple of grid)
grid: 64                  # the SS VAE's input grid
batch_size: 4             # official: 4 grids per GPU (batch_split 1)
min_score: null
max_sample_voxels: null
num_workers: 2
shuffle_buffer: 16
seed: 0
batches_per_epoch: null   # default: one pass over the filtered train samples, divided over the ranks
train_split: train
val_split: val
pin_memory: false
persistent_workers: false
multiprocessing_context: null
synthetic: null
