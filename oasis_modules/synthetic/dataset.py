"""``SyntheticDepthCompletion``: a dataset of generated scenes in the format of :mod:`oasis_modules.data`.

Every frame is rendered on demand from its index (and cached), with simulated LiDAR (street) or uniformly sampled
points (indoor, the NYUv2 protocol) as the sparse input, the exact depth as ground truth, and the monocular surrogate
as the relative map. It is a simulation: it makes the demo, the Lightning app and the tests runnable without any
download, and it is never a substitute for real data in a reported result.
"""

from __future__ import annotations

import functools
from collections import OrderedDict

import torch
from torch.utils.data import Dataset

from oasis_modules.synthetic.lidar import simulate_lidar, uniform_samples
from oasis_modules.synthetic.mde import simulate_relative_depth
from oasis_modules.synthetic.scenes import indoor_scene, street_scene

__all__ = ["SYNTHETIC_D_MAX", "SyntheticDepthCompletion"]

_SPLIT_OFFSET = {"train": 0, "val": 100_000, "test": 200_000}
_KINDS = ("street", "indoor")
SYNTHETIC_D_MAX = {"street": 80.0, "indoor": 10.0}
"""The depth range in metres of each kind of generated scene (KITTI's and NYUv2's ``d_max``)."""


def _below_top_beam(sparse: torch.Tensor, window: int = 31) -> torch.Tensor:
    """``(1, 1, H, W)`` mask of the rows at or below the top-most LiDAR return, smoothed over nearby columns."""
    hit = sparse[0, 0] > 0
    h, w = hit.shape
    rows = torch.arange(h).view(-1, 1).expand(h, w)
    top = torch.where(hit, rows, torch.full_like(rows, h)).amin(0).float()  # per column; h where no return
    # a column without returns takes the highest top of its neighbours (a min filter over columns)
    padded = torch.nn.functional.pad(top.view(1, 1, -1), (window // 2, window // 2), mode="replicate")
    top = -torch.nn.functional.max_pool1d(-padded, window, stride=1).view(-1)
    return (rows >= top.view(1, -1)).to(sparse.dtype).view(1, 1, h, w)


@functools.lru_cache(maxsize=64)
def _render_frame(
    kind: str,
    scene_seed: int,
    height: int,
    width: int,
    beams: int,
    azimuth_step: float,
    num_samples: int,
    strength: float,
    d_max: float,
    gt_coverage: str,
) -> dict:
    """Render one frame; shared by all dataset instances (the demo and the tests build several over one frame)."""
    if kind == "street":
        scene = street_scene(scene_seed, height, width)
        sparse = simulate_lidar(scene, beams, azimuth_step=azimuth_step, seed=scene_seed)
    else:
        scene = indoor_scene(scene_seed, height, width)
        sparse = uniform_samples(scene.depth, num_samples, seed=scene_seed)
    gt = torch.where(scene.depth <= d_max, scene.depth, torch.zeros_like(scene.depth))
    if gt_coverage == "lidar":
        gt = gt * _below_top_beam(sparse)
    relative = simulate_relative_depth(scene.depth, strength, seed=scene_seed)
    return {"image": scene.image[0], "sparse": sparse[0], "gt": gt[0], "relative": relative[0], "K": scene.intrinsics}


class SyntheticDepthCompletion(Dataset):
    """Generated street or indoor frames with sparse input, exact ground truth and a surrogate relative map.

    Samples are dicts like those of :mod:`oasis_modules.data`: ``image`` ``(3, H, W)`` in [0, 1], ``sparse``, ``gt``
    and ``relative`` ``(1, H, W)`` (metres, 0 = missing; ``relative`` is affine-invariant disparity), ``K``
    ``(3, 3)`` and ``key``. Frame ``i`` of a split is fully determined by ``(kind, split, i, seed)``; the splits use
    disjoint scene seeds. Frames are grouped ten to a "sequence" so that :func:`~oasis_modules.data.one_sequence_subset`
    applies.

    Args:
        kind: ``"street"`` (KITTI-like, 64-beam LiDAR, ``d_max`` 80 m) or ``"indoor"`` (NYU-like, 500 random points).
        split: ``"train"``, ``"val"`` or ``"test"``.
        size: number of frames.
        height: image height (default 352 street, 240 indoor).
        width: image width (default 1216 street, 320 indoor).
        beams: LiDAR beams for street scenes (64, 32 or 16); ``None`` keeps KITTI's line spacing in pixels at this
            height (64 at 352 rows, 32 at 176, 16 below 130).
        azimuth_step: the LiDAR's horizontal step in degrees; ``None`` keeps KITTI's spacing in pixels at this width
            (0.18 deg at 1216 columns).
        num_samples: sparse points for indoor scenes.
        strength: strength of the monocular surrogate (1 = calibrated to AbsRel 0.08).
        seed: shifts every scene seed, for a different draw of the whole dataset.
        cache: how many rendered frames to keep in memory.
        gt_coverage: ``"lidar"`` scores only the rows at or below the top LiDAR beam, as KITTI's annotated maps
            (accumulated LiDAR sweeps) do, which are empty in the upper third of the image; ``"dense"`` scores every
            surface within ``d_max``. ``None``: ``"lidar"`` for street scenes, ``"dense"`` for indoor ones.

    Examples:
        >>> ds = SyntheticDepthCompletion("indoor", size=3, height=48, width=64)
        >>> item = ds[0]
        >>> item["image"].shape, item["sparse"].shape, int((item["sparse"] > 0).sum()), item["key"]
        (torch.Size([3, 48, 64]), torch.Size([1, 48, 64]), 500, 'indoor/train/00000')

    """

    has_gt = True
    has_intrinsics = True
    relative_space = "disparity"

    def __init__(
        self,
        kind: str = "street",
        split: str = "train",
        size: int = 20,
        *,
        height: int | None = None,
        width: int | None = None,
        beams: int | None = None,
        azimuth_step: float | None = None,
        num_samples: int = 500,
        strength: float = 1.0,
        seed: int = 0,
        cache: int = 256,
        gt_coverage: str | None = None,
    ) -> None:
        if kind not in _KINDS:
            raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}.")
        if gt_coverage is None:
            gt_coverage = "lidar" if kind == "street" else "dense"
        if gt_coverage not in ("lidar", "dense"):
            raise ValueError(f"gt_coverage must be 'lidar' or 'dense', got {gt_coverage!r}.")
        self.gt_coverage = gt_coverage
        if split not in _SPLIT_OFFSET:
            raise ValueError(f"split must be one of {tuple(_SPLIT_OFFSET)}, got {split!r}.")
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= 100_000:
            raise ValueError(f"size must be an integer in 1..100000, got {size!r}.")
        self.kind, self.split, self.size = kind, split, size
        default = (352, 1216) if kind == "street" else (240, 320)
        self.height = default[0] if height is None else int(height)
        self.width = default[1] if width is None else int(width)
        if self.height < 8 or self.width < 8:
            raise ValueError(f"height and width must be at least 8, got {self.height}x{self.width}.")
        if beams is None:
            beams = min((64, 32, 16), key=lambda n: abs(n - 64 * self.height / 352))
        self.beams, self.num_samples, self.strength, self.seed = beams, num_samples, float(strength), int(seed)
        self.azimuth_step = 0.18 * 1216 / self.width if azimuth_step is None else float(azimuth_step)
        self.d_max = SYNTHETIC_D_MAX[kind]
        self.keys = [f"{kind}/{split}/{i:05d}" for i in range(size)]
        self.sequences = [f"{kind}/{split}/seq{i // 10:04d}" for i in range(size)]
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self._capacity = int(cache)

    def __len__(self) -> int:
        return self.size

    def index_of(self, key: str) -> int:
        return self.keys.index(key)

    def _render(self, index: int) -> dict:
        scene_seed = _SPLIT_OFFSET[self.split] + self.seed * 1_000_003 + index
        frame = _render_frame(
            self.kind,
            scene_seed,
            self.height,
            self.width,
            self.beams,
            self.azimuth_step,
            self.num_samples,
            self.strength,
            self.d_max,
            self.gt_coverage,
        )
        return {**frame, "key": self.keys[index]}

    def __getitem__(self, index: int) -> dict:
        if not -self.size <= index < self.size:
            raise IndexError(f"index {index} is out of range for a dataset of {self.size} frames.")
        index %= self.size
        item = self._cache.get(index)
        if item is None:
            item = self._render(index)
            if self._capacity > 0:
                self._cache[index] = item
                while len(self._cache) > self._capacity:
                    self._cache.popitem(last=False)
        return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in item.items()}

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(kind={self.kind!r}, split={self.split!r}, size={self.size}, "
            f"height={self.height}, width={self.width}, strength={self.strength})"
        )
