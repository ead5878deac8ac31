"""The real samples of ../shared/data: decoding with their documented units, and the prior against the baselines.

Skipped when ../shared/data is absent. See benchmarks/real_samples.py for what is real and what is simulated (the
relative map always is).
"""

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from real_samples import SHARED, real_tasks  # noqa: E402

from lightning_app.evaluate import method_table  # noqa: E402
from oasis_modules.data.formats import (  # noqa: E402
    read_diode_depth,
    read_nyu_raw_depth,
    read_sun_depth,
    read_tum_depth,
)
from oasis_modules.metrics import valid_depth_mask  # noqa: E402

pytestmark = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data is absent")


@functools.cache
def _tasks(set_name):
    return tuple(real_tasks(sets=(set_name,)))


def _errors(task, names):
    methods = method_table(task["d_max"])
    out = {}
    for name in names:
        with torch.no_grad():
            pred = methods[name](task)
        err = (pred.double() - task["gt"].double())[valid_depth_mask(task["gt"])]
        out[name] = (float(err.square().mean().sqrt()), float(err.abs().mean()))
    return out


NAMES = ("nearest-neighbour fill", "Laplace interpolation", "Poisson prior (training-free)")


def _set_means(set_name):
    tasks = _tasks(set_name)
    if not tasks:
        pytest.skip(f"{set_name} is absent")
    per = [_errors(t, NAMES) for t in tasks]
    return tasks, {n: tuple(np.mean([p[n][k] for p in per]) for k in (0, 1)) for n in NAMES}


@pytest.mark.parametrize("set_name", ["kitti_dc", "nyu_v2", "diode_indoor"])
def test_prior_beats_nearest_and_laplace_fills(set_name):
    _, means = _set_means(set_name)
    prior = means["Poisson prior (training-free)"]
    for baseline in ("nearest-neighbour fill", "Laplace interpolation"):
        assert prior[0] < means[baseline][0], (set_name, means)  # RMSE
        assert prior[1] < means[baseline][1], (set_name, means)  # MAE


def test_kitti_object_hold_out():
    # the relative map comes from the 80 % input only, so the prior has no more information than the fills:
    # it must beat nearest-neighbour and stay within 10 % of the harmonic fill
    tasks, means = _set_means("kitti_object")
    for t in tasks:
        density = float((t["sparse"] > 0).float().mean() + (t["gt"] > 0).float().mean())
        assert 0.035 < density < 0.05  # 4.0-4.5 % of the pixels carry a projected return
    prior = means["Poisson prior (training-free)"]
    assert prior[0] < means["nearest-neighbour fill"][0]
    assert prior[0] < 1.1 * means["Laplace interpolation"][0]


def test_decoded_units_match_the_documented_ranges():
    tasks = {(t["set"], t["name"]): t for s in ("kitti_dc", "nyu_v2", "diode_indoor") for t in _tasks(s)}
    if ("kitti_dc", "0000000005") in tasks:
        t = tasks[("kitti_dc", "0000000005")]
        lidar = t["sparse"][t["sparse"] > 0]
        assert 4.0 < float(lidar.min()) < 6.0 and 70 < float(lidar.max()) < 90  # 5.3-78 m
        both = (t["sparse"] > 0) & (t["gt"] > 0)
        assert float(((t["sparse"] - t["gt"]).abs()[both] < 0.5).float().mean()) > 0.9  # LiDAR agrees with GT
    if ("nyu_v2", "00000") in tasks:
        gt = tasks[("nyu_v2", "00000")]["gt"]
        assert float(gt[gt > 0].min()) > 0.5 and float(gt.max()) < 9.0  # 0.7-8.3 m
    if ("nyu_v2", "unidepth") in tasks:
        assert float(tasks[("nyu_v2", "unidepth")]["gt"].max()) < 10.0  # the 10 m saturation is not scored
    if ("diode_indoor", "00019_00183_indoors_000_010") in tasks:
        gt = tasks[("diode_indoor", "00019_00183_indoors_000_010")]["gt"]
        assert float(gt.max()) < 18.0 and float((gt > 0).float().mean()) > 0.98  # masked: no 197 m values


def test_format_decoders():
    fmt = SHARED / "rgbd_formats"
    if not fmt.is_dir():
        pytest.skip("rgbd_formats is absent")
    tum = read_tum_depth(fmt / "tum" / "TUM_depth.png")
    assert abs(float(tum[tum > 0].min()) - 1.46) < 0.02 and abs(float(tum.max()) - 9.33) < 0.01
    sun = read_sun_depth(fmt / "sun" / "SUN_depth.png")
    assert abs(float(sun[sun > 0].min()) - 1.06) < 0.01 and abs(float(sun.max()) - 9.87) < 0.01
    assert abs(float((sun > 0).mean()) - 0.818) < 0.005
    nyu = read_nyu_raw_depth(fmt / "nyu_raw" / "NYU_depth.pgm")
    assert abs(float(nyu[nyu > 0].min()) - 1.39) < 0.01 and abs(float(nyu.max()) - 6.69) < 0.01
    assert abs(float((nyu == 0).mean()) - 0.072) < 0.005  # the 2047 "no return" code
    diode = read_diode_depth(SHARED / "diode_indoor" / "00019_00183_indoors_000_040_depth.npz")
    assert float((diode > 0).mean()) > 0.999


def test_decoders_reject_wrong_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_tum_depth(tmp_path / "nope.png")
    np.savez(tmp_path / "bad.npz", depth=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="must hold 'depth' and 'mask'"):
        read_diode_depth(tmp_path / "bad.npz")
