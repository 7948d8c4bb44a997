# Full fine-tuning: all weights train, starting from `init_from` (the base); checkpoints and exports as for
# plain training. Pick a lower learning rate than pre-training, e.g. system.optimizer.lr=1e-5.
mode: full
