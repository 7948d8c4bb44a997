"""trellis2.callbacks: training utilities as Lightning callbacks, registered by name in ``CALLBACKS``.

| name | class | what |
|---|---|---|
| ``ema`` | :class:`EMA` | EMA of the trainable weights, saved as ``checkpoint["ema_state_dict"]`` |
| ``adaptive_grad_clip`` | :class:`AdaptiveGradClip` | clip at min(max_norm, p95 of the last 1000 norms) |
| ``skip_non_finite`` | :class:`SkipNonFinite` | skip steps with NaN/Inf gradients; fp16 loss-scale guard |
| ``step_progress_bar`` | :class:`StepProgressBar` | progress over ``global_step / max_steps`` for step-based runs |
| ``throughput`` | :class:`Throughput` | samples/voxels/tokens per second, memory |
| ``preemption_checkpoint`` | :class:`PreemptionCheckpoint` | checkpoint + stop on SIGTERM/SIGUSR1 |
| ``replica_check`` | :class:`ReplicaCheck` | parameters identical across DDP ranks |
| ``scvae_reconstruction`` | :class:`Reconstruction` | SC-VAE validation reconstructions (GLB, images) |
| ``validation_images`` | :class:`ValidationImages` | images a system makes in validation (``pl_module.validation_images``) to the loggers |
| ``data_stats`` | :class:`DataStatsLogger` | the shard data module's skipped-sample and shard-error counters |
| ``reconstruction_metrics`` | :class:`ReconstructionMetrics` | MD / CD / F1 / normal PSNR, LPIPS on a fixed val subset |
"""

from trellis2.callbacks.data_stats import DataStatsLogger
from trellis2.callbacks.ema import EMA
from trellis2.callbacks.grad_clip import AdaptiveGradClip
from trellis2.callbacks.metrics import ReconstructionMetrics
from trellis2.callbacks.non_finite import NonFiniteTrainingError, SkipNonFinite
from trellis2.callbacks.preemption import PreemptionCheckpoint, TrainingPreempted
from trellis2.callbacks.progress import StepProgressBar
from trellis2.callbacks.reconstruction import Reconstruction
from trellis2.callbacks.replica_check import ReplicaCheck, ReplicaDivergenceError
from trellis2.callbacks.throughput import Throughput
from trellis2.callbacks.validation_images import ValidationImages

__all__ = [
    "DataStatsLogger",
    "EMA",
    "AdaptiveGradClip",
    "ValidationImages",
    "SkipNonFinite",
    "NonFiniteTrainingError",
    "Throughput",
    "PreemptionCheckpoint",
    "StepProgressBar",
    "TrainingPreempted",
    "ReplicaCheck",
    "Reconstruction",
    "ReplicaDivergenceError",
    "ReconstructionMetrics",
]
