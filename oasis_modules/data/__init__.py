"""Datasets, few-shot subsets and LiDAR line subsampling for depth completion.

- :class:`KITTIDepthCompletion`, :class:`NYUv2DepthCompletion`, :class:`DepthFolder`: datasets whose samples are
  dicts of ``image`` (3, H, W) in [0, 1], ``sparse`` and ``gt`` (1, H, W) metres (0 = missing), optional
  ``relative`` (1, H, W) and ``K`` (3, 3), and a string ``key``.
- :func:`fewshot_subset`, :func:`one_sequence_subset`: seeded few-shot subsets of a training split, kept in list files.
- :func:`subsample_lidar_lines`: 64 to 32 or 16 LiDAR beams.
"""

from oasis_modules.data._base import DepthCompletionDataset
from oasis_modules.data.crop import KITTI_CROP, NYU_CROP, NYU_SIZE, crop_intrinsics, crop_window, resize_intrinsics
from oasis_modules.data.fewshot import (
    FewShotSplit,
    fewshot_subset,
    one_sequence_subset,
    read_subset_list,
    write_subset_list,
)
from oasis_modules.data.folder import DepthFolder
from oasis_modules.data.kitti import KITTI_DEPTH_SCALE, KITTI_SPLITS, KITTIDepthCompletion, kitti_lidar_to_camera
from oasis_modules.data.lidar import (
    HDL64E_BLOCK_BOUNDARY,
    HDL64E_EMITTER_HEIGHTS,
    HDL64E_MIN_SEPARATION,
    VELODYNE_TO_CAMERA_AXES,
    beam_labels,
    lidar_elevations,
    subsample_lidar_lines,
)
from oasis_modules.data.nyu import (
    NYU_INTRINSICS,
    NYU_RESOLUTIONS,
    NYU_SPLITS,
    NYUv2DepthCompletion,
    read_nyu_splits,
    sample_sparse,
)

__all__ = [
    "HDL64E_BLOCK_BOUNDARY",
    "HDL64E_EMITTER_HEIGHTS",
    "HDL64E_MIN_SEPARATION",
    "KITTI_CROP",
    "KITTI_DEPTH_SCALE",
    "KITTI_SPLITS",
    "NYU_CROP",
    "NYU_INTRINSICS",
    "NYU_SIZE",
    "NYU_RESOLUTIONS",
    "NYU_SPLITS",
    "VELODYNE_TO_CAMERA_AXES",
    "DepthCompletionDataset",
    "DepthFolder",
    "FewShotSplit",
    "KITTIDepthCompletion",
    "NYUv2DepthCompletion",
    "beam_labels",
    "crop_intrinsics",
    "crop_window",
    "fewshot_subset",
    "kitti_lidar_to_camera",
    "lidar_elevations",
    "one_sequence_subset",
    "read_nyu_splits",
    "read_subset_list",
    "resize_intrinsics",
    "sample_sparse",
    "subsample_lidar_lines",
    "write_subset_list",
]
