"""trellis2.systems"""

from trellis2.systems import scvae  # noqa: F401  (shape_vae, material_vae)
from trellis2.systems import flow  # noqa: F401  (flow_matching)
from trellis2.systems import ss_vae  # noqa: F401  (ss_vae)
from trellis2.systems import ss_flow  # noqa: F401  (ss_flow)
from trellis2.systems import slat_flow  # noqa: F401  (shape_flow, material_flow)
