"""What ``oasis-dc fit / validate / test / predict`` leave behind and print: checkpoints, logs, progress, maps."""

import contextlib
import csv
import io
import re
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest
from lightning.pytorch.callbacks import ModelCheckpoint

from lightning_app.callbacks import MetricsProgressBar, checkpoint_summary
from lightning_app.commands._args import CONFIG_DIR
from lightning_app.commands.cli import main

TINY = "--data.dataset_args={kind: street, height: 48, width: 160, size: 12}"
NO_BAR = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false"]


def _versions(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("version_*") if p.is_dir())


@pytest.fixture(scope="module")
def fit_run(tmp_path_factory):
    """One tiny fit with the bundled logger and progress bar (nothing disabled), its stdout and its warnings."""
    out = tmp_path_factory.mktemp("fit")
    stdout = io.StringIO()
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(stdout):
        warnings.simplefilter("always")
        code = main(["fit", "--config", "synthetic_street_10shot", TINY, "--trainer.max_steps=2",
                     "--data.steps_per_epoch=1", "--trainer.check_val_every_n_epoch=1", "--trainer.log_every_n_steps=1",
                     f"--trainer.default_root_dir={out}", f"--data.subset_dir={out / 'subsets'}",
                     "--trainer.enable_model_summary=false"])  # fmt: skip
    assert code == 0
    return SimpleNamespace(out=out, stdout=stdout.getvalue(), warnings=[str(w.message) for w in caught])


def test_fit_prints_the_best_and_the_last_checkpoint(fit_run):
    best = re.findall(r"best checkpoint \(val/rmse_mm = ([\d.]+)\): (\S+)\n", fit_run.stdout)
    last = re.findall(r"last checkpoint: (\S+)\n", fit_run.stdout)
    assert len(best) == 1 and len(last) == 1
    assert Path(best[0][1]).is_file() and Path(best[0][1]).name.startswith("best-") and float(best[0][0]) > 0
    assert Path(last[0]).is_file() and Path(last[0]).name == "last.ckpt"


def test_fit_says_none_where_there_is_no_best_checkpoint(tmp_path, capsys):
    # 1-shot holds no frames out: its checkpoint monitors nothing, so there is a last checkpoint but no best one
    assert main(["fit", "--config", "synthetic_street_1shot", TINY, "--trainer.fast_dev_run=1",
                 f"--trainer.default_root_dir={tmp_path}", *NO_BAR]) == 0  # fmt: skip
    best, last = capsys.readouterr().out.splitlines()[-2:]
    assert best == "best checkpoint: none (no checkpoint monitors a metric)"
    assert last.startswith("last checkpoint: ") and Path(last.split(": ", 1)[1]).is_file()


def test_checkpoint_summary_of_a_run_that_saved_nothing():
    trainer = SimpleNamespace(checkpoint_callbacks=[ModelCheckpoint(monitor="val/rmse_mm"), ModelCheckpoint()])
    assert checkpoint_summary(trainer) == [
        "best checkpoint: none (no checkpoint was saved on the monitored metric)",
        "last checkpoint: none",
    ]


def test_the_bundled_configs_declare_a_csv_logger_that_follows_the_run_folder():
    from _configs import composed

    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        logger = composed(path)["trainer"]["logger"]
        assert logger["class_path"] == "lightning.pytorch.loggers.CSVLogger", path.name
        assert "save_dir" not in logger.get("init_args", {}), path.name  # linked to trainer.default_root_dir


def test_fit_logs_csv_in_the_run_folder_and_lightning_does_not_warn_about_the_logger(fit_run):
    assert not [w for w in fit_run.warnings if "logger" in w.lower() or "tensorboard" in w.lower()]
    (version,) = _versions(fit_run.out)
    assert version == fit_run.out / "lightning_logs" / "version_0"
    rows = list(csv.DictReader((version / "metrics.csv").open()))
    assert any(r.get("val/rmse_mm") for r in rows) and any(r.get("train/loss") for r in rows)


def test_the_progress_bar_shows_a_few_metrics_in_metres(fit_run):
    postfixes = re.findall(r"it/s, ([^\]]*)\]", fit_run.stdout)
    assert postfixes, fit_run.stdout[-2000:]
    final = postfixes[-1]
    match = re.fullmatch(r"val_rmse=(\d+\.\d{3}) m, val_mae=(\d+\.\d{3}) m, loss=([^,]+), v_num=0", final)
    assert match, final
    assert not any("_mm=" in p or "pooled" in p or "irmse" in p or "e+" in p for p in postfixes)
    # for display only: the logged value stays in millimetres, the bar shows it in metres
    rows = [
        r for r in csv.DictReader((fit_run.out / "lightning_logs/version_0/metrics.csv").open()) if r["val/rmse_mm"]
    ]
    assert float(match[1]) == pytest.approx(float(rows[-1]["val/rmse_mm"]) / 1000, abs=5e-4)
    assert float(match[2]) == pytest.approx(float(rows[-1]["val/mae_mm"]) / 1000, abs=5e-4)


def test_the_progress_bar_labels_and_units():
    assert MetricsProgressBar.label("val/rmse_mm") == "val_rmse" and MetricsProgressBar.label("train/loss") == "loss"
    assert MetricsProgressBar.display("val/rmse_mm", 2310.4) == "2.310 m"
    assert MetricsProgressBar.display("val/irmse_1km", 12.345) == "12.3"


def test_predict_writes_in_the_run_folder_by_default_and_says_where(tmp_path, capsys):
    args = ["predict", "--config", "synthetic_street_1shot", TINY, f"--trainer.default_root_dir={tmp_path}", *NO_BAR]
    assert main(args) == 0
    folder = tmp_path / "predictions"
    maps = [p for p in folder.rglob("*.png") if not p.name.endswith("_preview.png")]
    assert len(maps) == 12 and len(list(folder.rglob("*_preview.png"))) == 12  # the synthetic test split (size 12)
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"wrote 12 depth map(s) (16-bit PNG, value = round(256 x metres)) and their previews to {folder}"
    )
    assert not _versions(tmp_path)  # no logger, so no version_N folder
    assert main(args) == 2  # the maps exist: refused in one line that says how to replace them
    assert "--writer.overwrite=true" in capsys.readouterr().err
    assert main([*args, "--writer.overwrite=true", "--writer.preview=false"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("wrote 12 depth map(s) (16-bit PNG")


def test_a_writer_on_the_command_line_replaces_the_default_one(tmp_path, capsys):
    mine = tmp_path / "mine"
    assert main(["predict", "--config", "synthetic_street_1shot", TINY, f"--trainer.default_root_dir={tmp_path}",
                 "--trainer.callbacks+=lightning_app.writer.DepthPredictionWriter",
                 f"--trainer.callbacks.output_dir={mine}", *NO_BAR]) == 0  # fmt: skip
    assert len(list(mine.rglob("*_preview.png"))) == 12 and not (tmp_path / "predictions").exists()
    assert capsys.readouterr().out.splitlines()[-1].endswith(f" to {mine}")


def test_validate_and_test_make_no_version_folder_unless_a_logger_is_asked_for(tmp_path):
    base = ["--config", "synthetic_street_10shot", TINY, f"--trainer.default_root_dir={tmp_path}",
            f"--data.subset_dir={tmp_path / 'subsets'}", "--trainer.limit_val_batches=1",
            "--trainer.limit_test_batches=1", *NO_BAR]  # fmt: skip
    assert main(["validate", *base]) == 0 and main(["test", *base]) == 0
    assert not _versions(tmp_path) and not (tmp_path / "lightning_logs").exists()
    assert main(["test", *base, "--trainer.logger=lightning.pytorch.loggers.CSVLogger"]) == 0
    (version,) = _versions(tmp_path)
    assert version.parent == tmp_path / "lightning_logs"  # save_dir follows default_root_dir
    assert "test/rmse_mm" in (version / "metrics.csv").read_text()


def test_predict_help_lists_the_writer_options(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["predict", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "--writer.output_dir" in out and "--writer.overwrite" in out


# ---------------------------------------------------------------- never a silent all-zero map


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_write_depth_png_refuses_a_non_finite_depth_naming_the_file_and_the_count(tmp_path, bad):
    import numpy as np

    from lightning_app.writer import write_depth_png

    depth = np.full((4, 5), 2.0, np.float32)
    depth[1, 2] = depth[3, 4] = bad
    target = tmp_path / "d.png"
    with pytest.raises(ValueError, match=r"d\.png'.* 2 NaN or infinite value\(s\) of 20 pixels"):
        write_depth_png(target, depth)
    assert not target.exists() and not list(tmp_path.iterdir())  # no file, no temporary


def test_write_depth_png_writes_negative_and_zero_depths_as_missing(tmp_path):
    import cv2
    import numpy as np

    from lightning_app.writer import write_depth_png

    path = write_depth_png(tmp_path / "d.png", np.array([[-1.0, 0.0, 1.5], [-1e-3, 2.0, 0.0]], np.float32))
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).tolist() == [[0, 0, 384], [0, 512, 0]]


def test_the_prediction_writer_refuses_a_nan_prediction(tmp_path):
    import torch

    from lightning_app.writer import DepthPredictionWriter

    writer = DepthPredictionWriter(output_dir=str(tmp_path))
    prediction = {"depth": torch.full((1, 1, 4, 5), float("nan")), "key": ["frame"]}
    with pytest.raises(ValueError, match="frame.png'.* 20 NaN or infinite value"):
        writer.write_on_batch_end(None, None, prediction, None, None, 0, 0)
    assert not list(tmp_path.rglob("*.png"))
