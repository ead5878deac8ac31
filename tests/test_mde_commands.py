import json
import pathlib
import re
import sys

import cv2
import numpy as np
import pytest
import safetensors.torch
import torch
from _mde_helpers import random_model

import lightning_app.commands.precompute_mde as commands
from lightning_app.commands.cli import main
from oasis_modules import mde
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
    assert _run("convert-weights", weights, dst) == 2  # a user error: exit status 2, as every command
    assert "exists; pass overwrite=True (--overwrite)" in capsys.readouterr().err
    assert dst.read_bytes() == before
    assert _run("convert-weights", tmp_path / "missing.pth", tmp_path / "x.safetensors") == 2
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
    assert _run("precompute-mde", *args) == 2
    assert "holds maps made with other settings (input_size: 28 there, 42 now)" in capsys.readouterr().err


def test_an_interrupted_run_leaves_only_whole_maps_and_finishes_later(weights, images, tmp_path, monkeypatch):
    out = tmp_path / "maps"
    real_write, calls = mde.write_map, []

    def write_then_die(path, array, **kw):
        if calls:
            raise KeyboardInterrupt
        calls.append(path)
        return real_write(path, array, **kw)

    monkeypatch.setattr(mde, "write_map", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        _run("precompute-mde", "--weights", weights, "--images", images, "--out", out, *FAST)
    assert sorted(p.name for p in out.iterdir()) == ["a.npy", MANIFEST_NAME]  # no partial or temporary file
    monkeypatch.setattr(mde, "write_map", real_write)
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
    assert _run("precompute-mde", "--weights", weights, "--images", tmp_path / "none", "--out", tmp_path / "o") == 2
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


# ---------------------------------------------------------------- convert-weights, --out


@pytest.fixture(scope="module")
def metric_named(weights, tmp_path_factory):
    """The random relative weights under an official metric file name: the name suggests a kind the file does not."""
    path = tmp_path_factory.mktemp("named") / "depth_anything_v2_metric_hypersim_vits.safetensors"
    path.write_bytes(weights.read_bytes())
    return path


def _recorded(path: pathlib.Path) -> dict:
    with safetensors.safe_open(str(path), "pt") as f:
        return f.metadata()


def test_convert_weights_warns_in_one_clean_line_of_a_kind_guessed_from_the_name(metric_named, tmp_path, capsys):
    dst = tmp_path / "guessed.safetensors"
    assert _run("convert-weights", metric_named, dst) == 0
    captured = capsys.readouterr()
    (line,) = captured.err.strip().splitlines()
    assert line.startswith("oasis-dc convert-weights: warning: ") and "the name suggests a metric model" in line
    assert "--kind metric" in line and "UserWarning" not in line and ".py:" not in line
    assert "kind unrecorded" in captured.out and "kind" not in _recorded(dst)


def test_convert_weights_records_the_kind_the_user_states(metric_named, tmp_path, capsys):
    dst = tmp_path / "stated.safetensors"
    assert _run("convert-weights", metric_named, dst, "--kind", "metric", "--max-depth", "20") == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err and "kind metric" in captured.out
    meta = _recorded(dst)
    assert meta["kind"] == "metric" and float(meta["max_depth"]) == 20.0
    with pytest.raises(ValueError, match="holds a metric model"):  # now a fact of the file, checked on loading
        load_depth_anything_v2(dst, kind="relative")


def test_the_cli_kinds_are_the_packages(capsys):
    from lightning_app.commands._args import MDE_KINDS
    from oasis_modules.mde import KINDS

    assert MDE_KINDS == KINDS


@pytest.mark.skipif(not pathlib.Path("/proc/self").is_dir(), reason="needs /proc, where no file can be created")
def test_convert_weights_names_the_destination_not_the_hidden_temporary(weights, capsys):
    assert _run("convert-weights", weights, "/proc/oasis_dc_test.safetensors") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "dst: cannot write '/proc/oasis_dc_test.safetensors'" in line and ".tmp" not in line


def test_precompute_out_must_be_a_folder(weights, images, tmp_path, capsys):
    (tmp_path / "r.npy").write_bytes(b"x")
    assert _run("precompute-mde", "--weights", weights, "--images", images, "--out", tmp_path / "r.npy", *FAST) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Errno" not in err
    assert "--out: expected a folder for the maps" in err and "got the file" in err
    assert _run("precompute-mde", "--weights", weights, "--images", tmp_path / "r.npy", "--out", tmp_path / "m") == 2
    assert "--images: expected a folder of images, got the file" in capsys.readouterr().err
    assert _run("precompute-mde", "--weights", tmp_path, "--images", images, "--out", tmp_path / "m") == 2
    assert "--weights: expected a checkpoint file" in capsys.readouterr().err and not (tmp_path / "m").exists()
    assert _run("convert-weights", weights, tmp_path) == 2
    assert "dst: expected the .safetensors file to write, got the folder" in capsys.readouterr().err


@pytest.mark.skipif(not pathlib.Path("/proc/self").is_dir(), reason="needs /proc, where no folder can be created")
def test_precompute_names_out_when_it_cannot_be_created(weights, images, capsys):
    assert _run("precompute-mde", "--weights", weights, "--images", images, "--out", "/proc/oasis_dc_maps", *FAST) == 2
    err = capsys.readouterr().err
    assert "--out: cannot write the maps in '/proc/oasis_dc_maps'" in err and ".tmp" not in err


# ---------------------------------------------------------------- guesses, option names, set-up errors


def test_convert_weights_warns_that_a_range_from_the_name_is_a_guess(metric_named, tmp_path, capsys):
    dst = tmp_path / "guessed_range.safetensors"
    assert _run("convert-weights", metric_named, dst, "--kind", "metric") == 0
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("oasis-dc convert-weights: warning: ") and "--max-depth 20 is a guess from its name" in line
    assert "max_depth" not in line and ".py:" not in line
    assert float(_recorded(dst)["max_depth"]) == 20.0


def test_convert_weights_messages_name_the_options(weights, tmp_path, capsys):
    assert _run("convert-weights", weights, tmp_path / "a.safetensors", "--encoder", "vitb") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--encoder vitb does not match" in line and "pass --encoder vits, or omit --encoder" in line
    assert "encoder=" not in line
    assert _run("convert-weights", weights, tmp_path / "b.safetensors", "--max-depth", "5") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--max-depth applies to --kind metric only; pass --kind metric with --max-depth 5.0" in line
    assert "kind=" not in line and "max_depth" not in line


def test_convert_weights_key_mismatch_is_one_short_line(weights, tmp_path, capsys):
    sd = safetensors.torch.load_file(weights)
    renamed = {k.replace("depth_head.", "head.", 1): v for k, v in sd.items()}
    safetensors.torch.save_file(renamed, tmp_path / "renamed.safetensors")
    assert _run("convert-weights", tmp_path / "renamed.safetensors", tmp_path / "c.safetensors") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "64 missing, 64 unexpected" in line and "more key(s) in" in line and len(line) < 800, len(line)


def _frame(tmp_path: pathlib.Path) -> list[str]:
    cv2.imwrite(str(tmp_path / "img.png"), np.full((20, 30, 3), 128, np.uint8))
    sparse = np.zeros((20, 30), np.uint16)
    sparse[::3, ::3] = np.arange(70, dtype=np.uint16).reshape(7, 10) * 40 + 512
    cv2.imwrite(str(tmp_path / "sparse.png"), sparse)
    return ["--image", str(tmp_path / "img.png"), "--sparse", str(tmp_path / "sparse.png")]


def test_complete_warns_in_one_clean_line_of_a_metric_named_file_and_takes_kind(metric_named, tmp_path, capsys):
    frame = [*_frame(tmp_path), "--weights", str(metric_named)]
    assert _run("complete", *frame, "--out", tmp_path / "a.png") == 0
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("oasis-dc complete: warning: ") and "holds a metric model" in line
    assert "pass --kind metric if the name is right" in line and ".py:" not in line and "kind=" not in line
    assert _run("complete", *frame, "--kind", "metric", "--max-depth", "20", "--out", tmp_path / "b.png") == 0
    assert capsys.readouterr().err == ""


def test_a_kornia_without_dinov2_is_one_line_naming_the_versions(weights, tmp_path, capsys, monkeypatch):
    import kornia

    monkeypatch.setitem(sys.modules, "kornia.feature.dedode.transformer.dinov2", None)
    argv = ["complete", *_frame(tmp_path), "--weights", str(weights), "--out", str(tmp_path / "o.png")]
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("oasis-dc complete: error: ") and "Traceback" not in line
    assert f"could not be imported from this kornia ({kornia.__version__})" in line
    assert "tested with 0.9.2" in line and "'kornia>=0.8,<0.10'" in line and "None in sys.modules" in line
    assert "does not have" not in line  # 0.9.2 is in the pinned range: the module is missing, not the release


def test_help_shows_every_default_once(capsys):
    for command in ("complete", "evaluate", "precompute-mde", "convert-weights"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = capsys.readouterr().out.split("options:", 1)[1]
        options = [" ".join(b.split()) for b in re.split(r"\n(?=  -)", text)]  # one block per option
        for block in options:
            assert block.count("default") <= 1, (command, block)
        assert "(518) (default: 518)" not in text
        for option in {"complete": ("--png-scale", "--kind", "--max-depth"), "evaluate": ("--space", "--kind"),
                       "precompute-mde": ("--max-depth", "--png-scale", "--input-size"),
                       "convert-weights": ("--max-depth",)}[command]:  # fmt: skip
            (block,) = [b for b in options if b.startswith(option + " ")]
            assert "default" in block, (command, block)


# ---------------------------------------------------------------- an empty --images folder


def test_precompute_refuses_an_images_folder_without_images(weights, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not an image")
    out = tmp_path / "maps"
    assert _run("precompute-mde", "--weights", weights, "--images", empty, "--out", out, *FAST) == 2
    std_out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--images" in lines[0] and "holds no image" in lines[0], err
    assert "--recursive" in lines[0] and "map(s) written" not in std_out and not out.exists()
