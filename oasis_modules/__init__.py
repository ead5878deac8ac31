"""oasis-dc: differentiable few-shot depth completion guided by a frozen monocular depth model (OASIS-DC).

The building blocks, each usable alone:

- :func:`poisson_prior`: the Poisson pseudo-depth prior, solved exactly by multigrid-preconditioned CG.
- :func:`align_scale_shift`: per-sample scale-and-shift alignment of a relative monocular map to sparse depth.
- :class:`PoissonPrior`: both, as an ``nn.Module`` without parameters.
- :func:`trusted_anchors` / :class:`TrustedAnchors`: drop LiDAR points seen through foreground edges (an option of
  the prior, the alignment and the model).
- :class:`ResidualHead`, :class:`HyperbolicAffinityRefiner` and the Poincare-ball operations: the learnable core;
  :class:`OASISDC`: the whole model; :class:`DepthCompletionLoss`: masked L1 + L2 and scale-invariant log losses.
- Subpackages: :mod:`oasis_modules.mde` (Depth Anything V2 from local weights, relative-map sources),
  :mod:`oasis_modules.data` (KITTI, NYUv2, folder datasets, few-shot subsets), :mod:`oasis_modules.metrics`
  (pooled and KITTI-devkit metrics), :mod:`oasis_modules.baselines` (classical fills), :mod:`oasis_modules.synthetic`
  (generated scenes, simulated LiDAR and monocular maps).
"""

from oasis_modules.alignment import MIN_DEPTH, align_scale_shift
from oasis_modules.allocator import retain_freed_memory
from oasis_modules.anchors import KITTI_LIDAR_OFFSET, TrustedAnchors, lidar_offset_from_extrinsics, trusted_anchors
from oasis_modules.hyperbolic import expmap0, logmap0, mobius_add, poincare_distance, project
from oasis_modules.losses import DepthCompletionLoss, l1_l2_loss, silog_loss
from oasis_modules.mde import (
    DepthAnythingV2,
    MonocularPrediction,
    RelativeDepthSource,
    as_relative_source,
    load_depth_anything_v2,
)
from oasis_modules.oasisdc import OASISDC, OASISDCOutput
from oasis_modules.poisson import (
    DEFAULT_MAX_ITER,
    DEFAULT_SYNC_FREE_ITER,
    MAX_ITER_BOUND,
    PoissonInfo,
    anchor_mask,
    poisson_prior,
)
from oasis_modules.prior import PoissonPrior
from oasis_modules.refiner import HyperbolicAffinityRefiner, RefinerExtras
from oasis_modules.residual_head import ResidualHead

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_MAX_ITER",
    "DEFAULT_SYNC_FREE_ITER",
    "KITTI_LIDAR_OFFSET",
    "MAX_ITER_BOUND",
    "MIN_DEPTH",
    "OASISDC",
    "DepthAnythingV2",
    "DepthCompletionLoss",
    "HyperbolicAffinityRefiner",
    "MonocularPrediction",
    "OASISDCOutput",
    "PoissonInfo",
    "PoissonPrior",
    "RefinerExtras",
    "RelativeDepthSource",
    "ResidualHead",
    "TrustedAnchors",
    "__version__",
    "align_scale_shift",
    "anchor_mask",
    "as_relative_source",
    "expmap0",
    "l1_l2_loss",
    "lidar_offset_from_extrinsics",
    "load_depth_anything_v2",
    "logmap0",
    "mobius_add",
    "poincare_distance",
    "poisson_prior",
    "project",
    "retain_freed_memory",
    "silog_loss",
    "trusted_anchors",
]
