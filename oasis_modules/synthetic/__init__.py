"""Procedural test scenes, a LiDAR simulator and a monocular-depth surrogate: simulations, not real data.

- :func:`street_scene`, :func:`indoor_scene`: ray-cast scenes with RGB, exact metric depth and intrinsics.
- :func:`simulate_lidar`: KITTI-like 64/32/16-beam sweeps with parallax, bleeding, noise and dropout;
  :func:`uniform_samples`: the NYUv2 protocol's N random valid pixels.
- :func:`simulate_relative_depth`: what a relative monocular model would output, calibrated to AbsRel 0.08.
- :func:`surrogate_relative_map`: the recipe for real frames, leak-free by default (made from the sparse input;
  ``source="gt"`` is the oracle-structure upper bound).
- :class:`SyntheticDepthCompletion`: all of it as a dataset in the format of :mod:`oasis_modules.data`.
"""

from oasis_modules.synthetic.dataset import SYNTHETIC_D_MAX, SyntheticDepthCompletion
from oasis_modules.synthetic.lidar import KITTI_LIDAR_OFFSET, hdl64_elevations, simulate_lidar, uniform_samples
from oasis_modules.synthetic.mde import SURROGATE_ABSREL, fitted_absrel, simulate_relative_depth
from oasis_modules.synthetic.scenes import SyntheticScene, indoor_scene, street_scene
from oasis_modules.synthetic.surrogate import SURROGATE_SOURCES, surrogate_relative_map

__all__ = [
    "SYNTHETIC_D_MAX",
    "KITTI_LIDAR_OFFSET",
    "SURROGATE_ABSREL",
    "SURROGATE_SOURCES",
    "SyntheticDepthCompletion",
    "SyntheticScene",
    "fitted_absrel",
    "hdl64_elevations",
    "indoor_scene",
    "simulate_lidar",
    "simulate_relative_depth",
    "street_scene",
    "surrogate_relative_map",
    "uniform_samples",
]
