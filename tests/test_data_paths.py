"""check_data_paths: a dataset root without the folders its stages read is one line before any Trainer."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lightning_app.commands.cli import main
from lightning_app.data_paths import check_data_paths, stages_read

QUIET = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false", "--trainer.logger=false"]


def _folder(root: Path, subs=("rgb", "sparse", "relative")) -> Path:
    for sub in subs:
        (root / sub).mkdir(parents=True)
    return root


def test_stages_follow_what_the_datamodule_sets_up(tmp_path):
    assert stages_read("fit") == ("train", "val")  # the whole split validates on the evaluation split
    assert stages_read("fit", shots=10) == stages_read("fit", one_sequence=True) == ("train",)  # held-out frames
    assert stages_read("validate") == ("val",) and stages_read("predict") == ("predict",)
    assert stages_read(None, shots=1) == ("train", "test")  # fewshot: fit and test
    with pytest.raises(ValueError, match="stages must be among .* got 'training'"):
        check_data_paths("folder", str(_folder(tmp_path)), stages=("training",))


def test_a_depth_folder_without_its_sub_folders_is_named(tmp_path):
    root = _folder(tmp_path / "data", subs=("rgb", "relative"))
    check_data_paths("folder", str(root))  # no stage: the root's existence only, as before
    with pytest.raises(FileNotFoundError, match=r"--data.root '.*data' has no sparse/ folder, which the train stage"):
        check_data_paths("folder", str(root), stages=("train",))
    check_data_paths("folder", str(root), dataset_args={"sparse_dir": "rgb"}, stages=("train",))
    with pytest.raises(FileNotFoundError, match=r"has no velodyne_raw/ folder, .*holding rgb/ and velodyne_raw/"):
        check_data_paths("folder", str(root), dataset_args={"sparse_dir": "velodyne_raw"}, stages=("train",))
    absolute = str(tmp_path / "elsewhere" / "rgb")  # an absolute rgb_dir: named as the option it is
    with pytest.raises(FileNotFoundError, match=r"^--data.dataset_args.rgb_dir '.*elsewhere/rgb' does not exist, "):
        check_data_paths("folder", str(root), dataset_args={"rgb_dir": absolute, "sparse_dir": "rgb"}, stages=["train"])
    (root / "sparse").mkdir()
    val = _folder(tmp_path / "val", subs=("sparse",))
    splits = {"val": str(val)}
    check_data_paths("folder", str(root), splits=splits, stages=("train",))  # a few-shot fit reads no val folder
    with pytest.raises(FileNotFoundError, match=r"^splits.val '.*val' has no rgb/ folder, which the val stage reads"):
        check_data_paths("folder", str(root), splits=splits, prefix="", stages=("train", "val"))


def test_only_the_paths_the_stages_read_are_asked_for(tmp_path):
    good = _folder(tmp_path / "good")
    missing = str(tmp_path / "nope")
    check_data_paths("folder", str(good), splits={"val": missing}, stages=stages_read("fit", shots=4))
    check_data_paths("folder", str(good), splits={"predict": missing}, stages=stages_read("fit", shots=4))
    check_data_paths("folder", missing, splits={"val": str(good)}, stages=stages_read("validate"))  # root unread
    with pytest.raises(FileNotFoundError, match=r"--data.root '.*nope' does not exist"):
        check_data_paths("folder", missing, splits={"val": str(good)}, stages=stages_read("test"))
    with pytest.raises(FileNotFoundError, match=r"--data.splits.val '.*nope' does not exist"):
        check_data_paths("folder", str(good), splits={"val": missing}, stages=stages_read("fit"))
    with pytest.raises(ValueError, match=r"--data.splits has 'tarin', which is no stage; the stages are \('train'"):
        check_data_paths("folder", str(good), splits={"tarin": str(good)}, stages=stages_read("fit"))


def test_each_stage_needs_relative_maps_and_good_name_patterns(tmp_path):
    root = _folder(tmp_path / "data", subs=("rgb", "sparse"))
    with pytest.raises(FileNotFoundError, match=r"the train stage reads a relative map per frame, and none is given: "
                       r"pass --data.relative, .*or put them in '.*data/relative'"):  # fmt: skip
        check_data_paths("folder", str(root), stages=("train",))
    check_data_paths("folder", str(root), relative=str(root), stages=("train",))
    (root / "relative").mkdir()
    check_data_paths("folder", str(root), stages=("train",))
    with pytest.raises(ValueError, match=r"^--data.dataset_args.sparse_glob must be a file name with exactly one \*"):
        check_data_paths("folder", str(root), dataset_args={"sparse_glob": "a?*"}, stages=("train",))


def test_a_kitti_root_is_checked_for_the_split_each_stage_reads(tmp_path):
    (tmp_path / "depth_selection" / "val_selection_cropped").mkdir(parents=True)
    maps = str(tmp_path)
    check_data_paths("kitti", str(tmp_path), maps, stages=("val", "test"))  # both read val_selection_cropped
    with pytest.raises(FileNotFoundError, match=r"has no data_depth_velodyne/train/ folder, which the train stage "
                       r"reads \(split 'train'\); expected the KITTI depth root"):  # fmt: skip
        check_data_paths("kitti", str(tmp_path), maps, stages=("train",))
    with pytest.raises(FileNotFoundError, match=r"depth_selection/test_depth_completion_anonymous/ .* predict stage"):
        check_data_paths("kitti", str(tmp_path), maps, stages=("predict",))
    (tmp_path / "data_depth_velodyne" / "val").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"has no data_depth_annotated/val/ folder, which the val stage"):
        check_data_paths("kitti", str(tmp_path), maps, splits={"val": "val"}, stages=("val",))
    with pytest.raises(ValueError, match=r"^--data.splits.val 'validation': split must be one of"):
        check_data_paths("kitti", str(tmp_path), maps, splits={"val": "validation"}, stages=("val",))
    with pytest.raises(FileNotFoundError, match="the val stage reads a relative map per frame, and none is given"):
        check_data_paths("kitti", str(tmp_path), stages=("val",))


@pytest.mark.parametrize(
    ("command", "options", "named"),
    [
        ("fit", ["--config", "kitti_1shot"], "--data.root '{root}' has no data_depth_velodyne/train/ folder"),
        ("test", ["--config", "kitti_1shot"], "--data.root '{root}' has no depth_selection/val_selection_cropped/"),
        ("fit", ["--data.dataset=folder"], "--data.root '{root}' has no rgb/ folder, which the train stage reads"),
    ],
)
def test_the_cli_refuses_a_root_without_its_layout_before_any_run_folder(tmp_path, capsys, command, options, named):
    root, runs = tmp_path / "somewhere_else", tmp_path / "runs"
    root.mkdir()
    argv = [command, *options, f"--data.root={root}", f"--trainer.default_root_dir={runs}", *QUIET]
    if "kitti_1shot" in options:  # its relative maps and raw images: any folder (the layout is what is refused)
        argv += [f"--data.relative={tmp_path}", f"--data.dataset_args.raw_root={tmp_path}"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"oasis-dc {command}: error: {named.format(root=root)}"), err
    assert not runs.exists()  # no lightning_logs/version_N: refused before the Trainer


def test_a_batch_without_relative_maps_names_its_frames():
    from lightning_app.module import OASISLitModule

    lit = OASISLitModule(d_max=10.0)
    batch = {"image": torch.rand(1, 3, 8, 8), "sparse": torch.zeros(1, 1, 8, 8), "gt": torch.ones(1, 1, 8, 8),
             "key": ["seq/0001"]}  # fmt: skip
    for step in (lit.training_step, lit.validation_step):
        with pytest.raises(ValueError, match=r"frame\(s\) \['seq/0001'\] have no relative map: .*--data.relative"):
            step(batch, 0)


def _frames_folder(root, frames=3):
    import cv2
    import numpy as np

    for sub in ("rgb", "sparse", "gt", "relative"):
        (root / sub).mkdir(parents=True)
    for i in range(frames):
        depth = np.full((24, 32), 3000 + 100 * i, np.uint16)
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), np.full((24, 32, 3), 90 + i, np.uint8))
        cv2.imwrite(str(root / "gt" / f"{i}.png"), depth)
        cv2.imwrite(str(root / "sparse" / f"{i}.png"), np.where(np.arange(32) % 3 == 0, depth, 0).astype(np.uint16))
        np.save(root / "relative" / f"{i}.npy", np.random.default_rng(i).random((24, 32)).astype(np.float32) + 0.5)
    return root


def test_a_folder_without_splits_never_scores_its_training_frames(tmp_path, capsys):
    from lightning_app.commands.train import fit_options_error

    root = _frames_folder(tmp_path / "mine")
    options = ["--data.dataset=folder", f"--data.root={root}", "--data.dataset_args.depth_scale=1000"]
    message = fit_options_error([*options, "--data.shots=1"], paths=True)  # fewshot's check: it fits, then tests
    assert message.startswith(f"--data.splits: the test stage would read the training folder {str(root)!r}")
    assert main(["fit", *options]) == 2  # a fit on the whole folder validates on it
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the val stage would read the training folder" in err
    assert not (tmp_path / "lightning_logs").exists()
    test_folder = _frames_folder(tmp_path / "held_out")
    split = f"--data.splits={{test: {test_folder}}}"
    assert fit_options_error([*options, "--data.shots=1", split], paths=True) is None


def test_the_datamodule_refuses_to_test_on_the_frames_it_trained_on(tmp_path):
    from lightning_app.datamodule import DepthCompletionDataModule

    root = _frames_folder(tmp_path / "mine")
    dm = DepthCompletionDataModule("folder", root=str(root), dataset_args={"depth_scale": 1000.0}, shots=1,
                                   subset_dir=None)  # fmt: skip
    dm.setup("fit")  # a few-shot fit validates on its held-out frames: allowed
    with pytest.raises(ValueError, match=r"^splits: the test stage would read the training folder"):
        dm.setup("test")
    fresh = DepthCompletionDataModule("folder", root=str(root), dataset_args={"depth_scale": 1000.0})
    fresh.setup("test")  # a model trained elsewhere may be tested on the whole folder
    assert len(fresh.test_set) == 3
    with pytest.raises(ValueError, match=r"^splits: the val stage would read the training folder"):
        DepthCompletionDataModule("folder", root=str(root), dataset_args={"depth_scale": 1000.0}).setup("fit")
