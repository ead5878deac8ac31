"""oasis-dc: differentiable few-shot depth completion guided by a frozen monocular depth model (OASIS-DC).

The building blocks, each usable alone:

- :func:`poisson_prior`: the Poisson pseudo-depth prior, solved exactly by multigrid-preconditioned CG.
- :func:`align_scale_shift`: per-sample scale-and-shift alignment of a relative monocular map to sparse depth.
- :class:`PoissonPrior`: both, as an ``nn.Module`` without parameters.
"""

from oasis_modules.alignment import MIN_DEPTH, align_scale_shift
from oasis_modules.poisson import DEFAULT_MAX_ITER, PoissonInfo, anchor_mask, poisson_prior
from oasis_modules.prior import PoissonPrior

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_MAX_ITER",
    "MIN_DEPTH",
    "PoissonInfo",
    "PoissonPrior",
    "__version__",
    "align_scale_shift",
    "anchor_mask",
    "poisson_prior",
]
