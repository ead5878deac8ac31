import json
import pathlib

import cv2
import numpy as np
import pytest
import safetensors.torch
import torch
from _mde_helpers import random_model

import lightning_app.mde_commands as commands
from lightning_app.cli import main
from oasis_modules.mde import MANIFEST_NAME, PrecomputedSource, load_depth_anything_v2, read_map

KITTI_IMAGE = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_dc" / "image"
FAST = ["--input-size", "28", "--no-progress"]


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "depth_anything_v2_vits.safetensors"
    safetensors.torch.save_file(random_model("vits", seed=13).state_dict(), path)
    return path


@pytest.fixture
def images(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name, size in (("a.png", (20, 30)), ("b.jpg", (20, 30)), ("c.png", (25, 17))):
        cv2.imwrite(str(folder / name), (rng.random((*size, 3)) * 255).astype(np.uint8))
    (folder / "notes.txt").write_text("not an image")
    return folder


def _run(*args):
    return main([str(a) for a in args])


def test_help_lists_the_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "convert-weights" in out and "precompute-mde" in out


def test_convert_weights_writes_a_loadable_file_and_keeps_an_existing_one(weights, tmp_path, capsys):
    dst = tmp_path / "out.safetensors"
    assert _run("convert-weights", weights, dst, "--kind", "relative") == 0
    assert "encoder vits, kind relative" in capsys.readouterr().out
    assert load_depth_anything_v2(dst).encoder == "vits"
    before = dst.read_bytes()
    assert _run("convert-weights", weights, dst) == 1
    assert "exists; pass overwrite=True (--overwrite)" in capsys.readouterr().err
    assert dst.read_bytes() == before
    assert _run("convert-weights", tmp_path / "missing.pth", tmp_path / "x.safetensors") == 1
    assert "does not exist" in capsys.readouterr().err


def test_precompute_writes_the_model_maps_and_resumes(weights, images, tmp_path, capsys):
    out = tmp_path / "maps"
    assert (
        _run("precompute-mde", "--weights", weights, "--images", images, "--out", out, "--batch-size", "2", *FAST) == 0
    )
    assert "3 map(s) written, 0 already there, 0 failed" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["a.npy", "b.npy", "c.npy", MANIFEST_NAME]
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["encoder"] == "vits" and manifest["space"] == "disparity" and manifest["input_size"] == 28
    model = load_depth_anything_v2(weights)
    for name in ("a.png", "b.jpg", "c.png"):
        with torch.no_grad():
            expected = model.infer(commands.read_rgb(images / name), input_size=28).value[0, 0].numpy()
        np.testing.assert_allclose(
            read_map(out / (name[0] + ".npy")), expected, rtol=1e-4, atol=1e-5
        )  # batched vs single
    source = PrecomputedSource(out)  # the manifest tells it the format and the space
    assert source(commands.read_rgb(images / "c.png"), names=["c.png"]).value.shape == (1, 1, 25, 17)

    stamp = (out / "b.npy").stat().st_mtime_ns
    (out / "a.npy").unlink()
    assert _run("precompute-mde", "--weights", weights, "--images", images, "--out", out, *FAST) == 0
    assert "1 map(s) written, 2 already there, 0 failed" in capsys.readouterr().out
    assert (out / "a.npy").is_file() and (out / "b.npy").stat().st_mtime_ns == stamp  # done work is kept


def test_resuming_with_other_settings_is_refused(weights, images, tmp_path, capsys):
    out = tmp_path / "maps"
    assert _run("precompute-mde", "--weights", weights, "--images", images, "--out", out, *FAST) == 0
    capsys.readouterr()
    args = ("--weights", weights, "--images", images, "--out", out, "--input-size", "42", "--no-progress")
    assert _run("precompute-mde", *args) == 1
    assert "holds maps made with other settings (input_size: 28 there, 42 now)" in capsys.readouterr().err


def test_an_interrupted_run_leaves_only_whole_maps_and_finishes_later(weights, images, tmp_path, monkeypatch):
    out = tmp_path / "maps"
    real_write, calls = commands.write_map, []

    def write_then_die(path, array, **kw):
        if calls:
            raise KeyboardInterrupt
        calls.append(path)
        return real_write(path, array, **kw)

    monkeypatch.setattr(commands, "write_map", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        _run("precompute-mde", "--weights", weights, "--images", images, "--out", out, *FAST)
    assert sorted(p.name for p in out.iterdir()) == ["a.npy", MANIFEST_NAME]  # no partial or temporary file
    monkeypatch.setattr(commands, "write_map", real_write)
    assert _run("precompute-mde", "--weights", weights, "--images", images, "--out", out, *FAST) == 0
    assert sorted(p.name for p in out.glob("*.npy")) == ["a.npy", "b.npy", "c.npy"]


def test_broken_images_are_reported_and_the_rest_written(weights, images, tmp_path, capsys):
    (images / "d.png").write_bytes(b"not a png")
    out = tmp_path / "maps"
    args = ("--weights", weights, "--images", images, "--out", out, "--format", "png", "--png-scale", "1000")
    assert _run("precompute-mde", *args, *FAST) == 1
    captured = capsys.readouterr()
    assert "3 map(s) written, 0 already there, 1 failed" in captured.out
    assert "failed: d.png: " in captured.err and "could not be decoded as an image" in captured.err
    assert sorted(p.name for p in out.glob("*.png")) == ["a.png", "b.png", "c.png"]
    assert read_map(out / "a.png", png_scale=1000).shape == (20, 30)


def test_progress_bar_and_argument_errors(weights, images, tmp_path, capsys):
    assert (
        _run("precompute-mde", "--weights", weights, "--images", images, "--out", tmp_path / "m", "--input-size", "28")
        == 0
    )
    assert "precompute-mde" in capsys.readouterr().err  # the tqdm bar goes to stderr
    with pytest.raises(SystemExit):
        _run("precompute-mde", "--weights", weights, "--images", images, "--out", tmp_path / "n", "--format", "png")
    assert "--format png needs a positive --png-scale" in capsys.readouterr().err
    assert _run("precompute-mde", "--weights", weights, "--images", tmp_path / "none", "--out", tmp_path / "o") == 1
    assert "image folder" in capsys.readouterr().err and not (tmp_path / "o").exists()


@pytest.mark.skipif(not KITTI_IMAGE.is_dir(), reason="shared/data is absent")
def test_precompute_on_real_kitti_frames(weights, tmp_path):
    out = tmp_path / "kitti"
    assert _run("precompute-mde", "--weights", weights, "--images", KITTI_IMAGE, "--out", out, *FAST) == 0
    maps = sorted(out.glob("*.npy"))
    assert [p.stem for p in maps] == sorted(p.stem for p in KITTI_IMAGE.glob("*.png"))
    for path in maps:
        m = read_map(path)
        assert m.shape == (375, 1242) and np.isfinite(m).all() and m.min() >= 0
