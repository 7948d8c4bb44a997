"""trellis2.models — ``torch.nn`` modules. Importing this package registers the built-in models in
:data:`trellis2.registry.MODELS`."""

from trellis2.models import scvae  # noqa: F401  (registers the SC-VAE modules)
from trellis2.models import ss_vae  # noqa: F401  (registers the sparse-structure VAE)
from trellis2.models import dit  # noqa: F401  (registers the flow DiTs and their official builders)
from trellis2.models.build import build, preset_kwargs, preset_names  # noqa: E402,F401
from trellis2.models.official import build_official, load_official  # noqa: E402,F401
