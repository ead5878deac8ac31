"""The real samples of ../shared/data: decoding with their documented units, and the prior against the baselines.

Skipped when ../shared/data is absent. See benchmarks/real_samples.py for what is real and what is simulated (the
relative map always is). The method assertions use the leak-free map (made from the sparse input only); the
oracle-structure map (made from the ground truth) is asserted on separately, as an upper bound.
"""

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from real_samples import SHARED, real_tasks  # noqa: E402

from lightning_app.evaluation import method_table  # noqa: E402
from oasis_modules.data.formats import (  # noqa: E402
    read_diode_depth,
    read_nyu_raw_depth,
    read_sun_depth,
    read_tum_depth,
)
from oasis_modules.metrics import valid_depth_mask  # noqa: E402
from oasis_modules.synthetic import surrogate_relative_map  # noqa: E402

pytestmark = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data is absent")


@functools.cache
def _tasks(set_name):
    return tuple(real_tasks(sets=(set_name,)))


def _errors(task, names, relative="relative"):
    methods = method_table(task["d_max"])
    batch = {**task, "relative": task[relative]}
    out = {}
    for name in names:
        with torch.no_grad():
            pred = methods[name](batch)
        err = (pred.double() - task["gt"].double())[valid_depth_mask(task["gt"])]
        out[name] = (float(err.square().mean().sqrt()), float(err.abs().mean()))
    return out


NAMES = ("nearest-neighbour fill", "Laplace interpolation", "Poisson prior (training-free)")
PRIOR = "Poisson prior (training-free)"
SETS = ["kitti_dc", "nyu_v2", "diode_indoor", "kitti_object"]


@functools.cache
def _set_means(set_name, relative="relative"):
    tasks = _tasks(set_name)
    if not tasks:
        pytest.skip(f"{set_name} is absent")
    per = [_errors(t, NAMES, relative) for t in tasks]
    return tasks, {n: tuple(np.mean([p[n][k] for p in per]) for k in (0, 1)) for n in NAMES}


@pytest.mark.parametrize("set_name", SETS)
def test_the_relative_map_is_made_from_the_sparse_input_only(set_name):
    # leak-free: the map is the library's surrogate of the input, a function of nothing that is scored
    tasks = _tasks(set_name)
    if not tasks:
        pytest.skip(f"{set_name} is absent")
    for t in tasks:
        assert torch.equal(t["relative"], surrogate_relative_map(t["sparse"], 1.0, t["seed"]))
        assert not torch.equal(t["relative"], t["relative_oracle"])


@pytest.mark.parametrize("set_name", SETS)
def test_leak_free_prior_matches_the_laplace_fill_and_beats_nearest(set_name):
    # A map simulated from the Laplace fill of the input carries no structure that fill lacks: the prior it guides
    # lands within -10 % / +15 % of the Laplace fill's RMSE (measured, mean over the set's frames: kitti_dc 0.96,
    # nyu_v2 0.93, diode_indoor 1.11, kitti_object 1.02; with the oracle map the ratios are 0.73, 0.29, 0.86 and
    # 0.87, so the lower bound catches a map that has seen the ground truth). Nearest-neighbour fill it beats on
    # every set (ratios 0.77, 0.92, 0.87, 0.80).
    _, means = _set_means(set_name)
    prior, laplace, nearest = means[PRIOR], means["Laplace interpolation"], means["nearest-neighbour fill"]
    assert np.isfinite(prior).all(), (set_name, means)
    assert 0.9 * laplace[0] < prior[0] < 1.15 * laplace[0], (set_name, means)
    assert prior[0] < 0.95 * nearest[0], (set_name, means)


@pytest.mark.parametrize("set_name", ["kitti_dc", "nyu_v2"])
def test_leak_free_prior_edges_out_the_laplace_fill_on_kitti_dc_and_nyu(set_name):
    # what the leak-free table shows on these two sets, every frame alike (RMSE ratio 0.96-0.97 and 0.91-0.95): the
    # surrogate's blur and warp make the prior a slightly different, smoother interpolant of the same points;
    # on diode_indoor (1.06-1.17) and kitti_object (0.97-1.04) it does not edge it out
    _, means = _set_means(set_name)
    assert means[PRIOR][0] < 0.98 * means["Laplace interpolation"][0], (set_name, means)
    assert means[PRIOR][1] < means["Laplace interpolation"][1], (set_name, means)  # MAE


@pytest.mark.parametrize("set_name", SETS)
def test_oracle_structure_upper_bound(set_name):
    # ORACLE, not a result: the map made from the ground truth carries the scene's true structure, and the prior it
    # guides is what a monocular map with that structure would give (RMSE / Laplace: 0.73, 0.29, 0.86, 0.87)
    _, oracle = _set_means(set_name, "relative_oracle")
    _, leak_free = _set_means(set_name)
    assert oracle[PRIOR][0] < 0.9 * oracle["Laplace interpolation"][0], (set_name, oracle)
    assert oracle[PRIOR][0] < 0.95 * leak_free[PRIOR][0], (set_name, oracle, leak_free)


def test_kitti_object_hold_out():
    tasks, _ = _set_means("kitti_object")
    for t in tasks:
        density = float((t["sparse"] > 0).float().mean() + (t["gt"] > 0).float().mean())
        assert 0.035 < density < 0.05  # 4.0-4.5 % of the pixels carry a projected return
        assert not bool(((t["sparse"] > 0) & (t["gt"] > 0)).any())  # the scored 20 % are not in the input


def test_sync_free_prior_equals_the_default_path_on_the_real_kitti_frames():
    from oasis_modules import PoissonPrior

    tasks = _tasks("kitti_dc")
    if not tasks:
        pytest.skip("kitti_dc is absent")
    for t in tasks:
        with torch.no_grad():
            want = PoissonPrior(d_max=80.0)(t["relative"], t["sparse"], return_aligned=True)
            got = PoissonPrior(d_max=80.0, sync_free=True)(t["relative"], t["sparse"], return_aligned=True)
        for a, b in zip(got, want, strict=True):  # the prior and the aligned map, in metres
            assert float((a - b).abs().max()) < 1e-3, (t["name"], float((a - b).abs().max()))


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
