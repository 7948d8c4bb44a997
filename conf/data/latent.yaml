# Latent shards for the flow models (trellis2.data.latents.LatentDataModule), written by the encoding tool:
# sparse latents latent_<name>.npz, structure latents ss_<name>.npy, prompt features cond_<name>.npy
# and/or the prompt views of the prepared shards.
name: latent
path: ${oc.select:paths.data_dir,data}/latents
datasets: null
latent: shape_512         # latent_<name>.npz (null for the sparse-structure flow)
ss: null                  # ss_<name>.npy
cond: null                # cond_<name>.npy, precomputed image features
image_size: 518           # prompt view resized to this (null: no images)
min_score: null
max_tokens_per_sample: null
max_voxels: 32768         # token budget of one micro-batch
max_batch_size: null
num_workers: 2
shuffle_buffer: 16
seed: 0
batches_per_epoch: null
train_split: train
val_split: val
pin_memory: false
persistent_workers: false
multiprocessing_context: null  # DataLoader worker start method: fork | spawn | forkserver (null: the platform's)
