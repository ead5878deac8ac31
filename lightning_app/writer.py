"""Writing depth maps: KITTI-format 16-bit PNGs and colour-mapped previews, atomically.

Every file goes through :func:`oasis_modules.mde.maps_io.atomic_write`: a hidden temporary file
(``.<name>.<8 random>.tmp``) beside the target, synced and renamed into place. A temporary file left by a killed run
is removed by the first write to its folder once it is more than an hour old (``STALE_TEMP_AGE_S``); a younger one,
which a concurrent writer may still be filling, and any file of another name are left alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter

from lightning_app.figures import preview_with_ground_truth
from oasis_modules.mde.maps_io import atomic_write

__all__ = ["KITTI_SCALE", "DepthPredictionWriter", "write_depth_png", "write_png_atomic"]

KITTI_SCALE = 256.0
_MAX_UINT16 = 65535


def write_png_atomic(path: str | os.PathLike, array: np.ndarray, *, overwrite: bool = True) -> Path:
    """Write ``array`` as a PNG at ``path`` atomically (a temporary file in the same folder, then ``os.replace``).

    A reader never sees a half-written file, and an existing file is only replaced once the new one is complete
    (never with ``overwrite=False``: a file that appeared meanwhile is a ``FileExistsError``); stale temporary files
    of a killed run in the folder are cleaned as described in the module's documentation.
    """
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise RuntimeError(f"could not encode a PNG for {path} (array of shape {array.shape}, dtype {array.dtype}).")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: f.write(buf.tobytes()), overwrite=overwrite)


def write_depth_png(
    path: str | os.PathLike, depth: torch.Tensor | np.ndarray, scale: float = KITTI_SCALE, *, overwrite: bool = True
) -> Path:
    """Save metric depth ``(H, W)`` (or ``(1, H, W)``) as a 16-bit PNG, ``value = round(depth * scale)``, 0 = missing.

    The KITTI depth-completion format has ``scale = 256``: depths up to 255.99 m, a resolution of 3.9 mm. Zero and
    negative depths are written as 0 (missing): the format has no negative values, and no completion method here
    returns one (they clamp to ``[0, d_max]``). A NaN or infinite depth is refused instead: written as 0 it would pass
    for a missing pixel, and a map that is all NaN (a checkpoint with NaN weights) for an empty one.

    Raises:
        ValueError: naming ``path``, if ``depth`` holds a NaN or infinite value (the count is in the message; nothing
            is written), or if a depth does not fit in 16 bits at this scale (rather than wrapping around silently).
        FileExistsError: with ``overwrite=False``, if a file is at ``path`` when the map is complete.

    """
    d = depth.detach().float().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth, np.float32)
    d = np.squeeze(d)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W) or (1, H, W), got shape {tuple(np.shape(depth))}.")
    bad = int(d.size - np.count_nonzero(np.isfinite(d)))
    if bad:
        raise ValueError(
            f"refusing to write {str(path)!r}: the depth map holds {bad} NaN or infinite value(s) of {d.size} pixels "
            "(non-finite model weights or input?); nothing was written."
        )
    d = np.where(d > 0, d, 0.0)
    if d.max(initial=0.0) * scale > _MAX_UINT16 + 0.5:
        raise ValueError(
            f"{str(path)!r}: depth up to {d.max():.2f} m does not fit a 16-bit PNG at scale {scale} "
            f"(max {_MAX_UINT16 / scale:.2f} m)."
        )
    return write_png_atomic(path, np.round(d * scale).astype(np.uint16), overwrite=overwrite)


class DepthPredictionWriter(BasePredictionWriter):
    """Write every predicted frame to ``output_dir/<key>.png`` (16-bit, KITTI scale) and a colour preview.

    ``oasis-dc predict`` adds one by default (``--writer.*`` sets its options) unless ``--trainer.callbacks`` holds
    a prediction writer already, and prints :meth:`summary` at the end.

    Args:
        output_dir: the output folder; keys with / make sub-folders. None (the default): predictions/ in the run's
            folder (trainer.default_root_dir), resolved when prediction starts.
        preview: also write <key>_preview.png beside each map: the prediction with its colour bar, and beside it
            the frame's ground truth with the prediction's RMSE when the batch holds one (preview_with_ground_truth).
        d_max: the preview colour range's far end.
        overwrite: replace existing files; otherwise an existing output raises before anything is written.

    Attributes:
        written: every file written, previews included, in order.
        num_maps: the depth maps (previews not counted) of the last prediction run, over all processes.

    """

    def __init__(
        self, output_dir: str | None = None, preview: bool = True, d_max: float | None = None, overwrite: bool = False
    ):
        super().__init__(write_interval="batch")
        self._given_dir = None if output_dir is None else Path(output_dir)
        self.output_dir: Path | None = self._given_dir
        self.preview = preview
        self.d_max = d_max
        self.overwrite = overwrite
        self.written: list[Path] = []
        self.num_maps = 0
        self._maps_here = 0

    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if self._given_dir is None:
            self.output_dir = Path(trainer.default_root_dir) / "predictions"

    def on_predict_start(self, trainer, pl_module) -> None:
        self._maps_here = 0

    def on_predict_end(self, trainer, pl_module) -> None:
        if trainer.world_size > 1:  # every process writes its share of the frames: count them all
            count = torch.tensor(self._maps_here, device=pl_module.device, dtype=torch.int64)
            self.num_maps = int(trainer.strategy.reduce(count, reduce_op="sum"))
        else:
            self.num_maps = self._maps_here

    def summary(self) -> str:
        """One line: how many depth maps the last run wrote, and where."""
        what = f"{self.num_maps} depth map(s) (16-bit PNG, value = round(256 x metres))"
        return f"wrote {what}{' and their previews' if self.preview else ''} to {self.output_dir}"

    def _target(self, key: str) -> Path:
        rel = Path(key)
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"a sample key must be a relative path without '..' to name a file, got {key!r}.")
        return self.output_dir / f"{key}.png"

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx):
        if self.output_dir is None:  # used outside a Trainer's setup
            raise ValueError("DepthPredictionWriter has no output_dir: pass one, or let a Trainer set it up.")
        keys = prediction.get("key") or [f"{batch_idx:06d}_{i}" for i in range(prediction["depth"].shape[0])]
        for i, key in enumerate(keys):
            target = self._target(str(key))
            if target.exists() and not self.overwrite:
                raise FileExistsError(
                    f"{target} exists; pass overwrite=True to replace it (oasis-dc predict: --writer.overwrite=true), "
                    "or another output_dir (--writer.output_dir)."
                )
            self.written.append(write_depth_png(target, prediction["depth"][i], overwrite=self.overwrite))
            self._maps_here += 1
            if self.preview:
                png = target.with_name(target.stem + "_preview.png")
                gt = batch.get("gt") if isinstance(batch, dict) else None
                image = preview_with_ground_truth(prediction["depth"][i], None if gt is None else gt[i], self.d_max)
                self.written.append(write_png_atomic(png, image, overwrite=self.overwrite))
