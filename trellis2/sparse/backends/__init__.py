"""Built-in sparse-convolution backends, registered in ``SPARSE_CONV_BACKENDS``.

- ``torch``: pure PyTorch (masked grouped GEMM / per-offset gather-GEMM-scatter), every device.
- ``triton``: masked implicit GEMM with split-K in Triton (GPU; CPU tensors run in Triton's interpreter).

See :mod:`trellis2.sparse.backends.base` for the interface and the selection order.
"""

from .base import (
    DEFAULT_BACKEND,
    ENV_VAR,
    SparseConvBackend,
    get_backend,
    get_default_backend,
    resolve_backend_name,
    set_default_backend,
    use_backend,
)
from .torch_backend import TorchBackend
from .triton_backend import TritonBackend  # registers 'triton'; triton itself is imported on first use

__all__ = [
    "DEFAULT_BACKEND",
    "ENV_VAR",
    "SparseConvBackend",
    "TorchBackend",
    "TritonBackend",
    "get_backend",
    "get_default_backend",
    "resolve_backend_name",
    "set_default_backend",
    "use_backend",
]
