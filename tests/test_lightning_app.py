import csv
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from lightning_app.commands.cli import main
from lightning_app.commands.fewshot import summarize
from lightning_app.datamodule import DepthCompletionDataModule
from lightning_app.module import OASISLitModule, _warmup_cosine
from oasis_modules.synthetic import SyntheticDepthCompletion

ROOT = Path(__file__).resolve().parents[1]
TINY = "--data.dataset_args={kind: street, height: 48, width: 160, size: 12}"
QUIET = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false", "--trainer.logger=false"]


def _cli(*args):
    return main([*args, *QUIET])


def _ckpts(root: Path):
    return sorted(root.rglob("*.ckpt"))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    code = _cli(
        "fit",
        "--config",
        "synthetic_street_10shot",
        TINY,
        "--trainer.max_steps=4",
        "--data.steps_per_epoch=2",
        "--trainer.check_val_every_n_epoch=1",
        f"--trainer.default_root_dir={out}",
        f"--data.subset_dir={out / 'subsets'}",
    )
    assert code == 0
    return out


def test_fit_writes_checkpoints_and_a_subset_list(fitted):
    names = [p.name for p in _ckpts(fitted)]
    assert "last.ckpt" in names and any(n.startswith("best-") for n in names)
    lists = list((fitted / "subsets").glob("*.txt"))
    assert len(lists) == 1 and "synthetic_10shot_seed0" in lists[0].name


def test_fast_dev_run_of_fit_validate_and_test(tmp_path):
    for cmd in ("fit", "validate", "test"):
        assert _cli(cmd, "--config", "synthetic_street_1shot", TINY, "--trainer.fast_dev_run=1",
                    f"--trainer.default_root_dir={tmp_path}") == 0  # fmt: skip


def test_predict_writes_kitti_pngs_and_previews(fitted, tmp_path):
    ckpt = next(p for p in _ckpts(fitted) if p.name == "last.ckpt")
    out = tmp_path / "pred"
    code = _cli(
        "predict", "--config", "synthetic_street_10shot", TINY, f"--ckpt_path={ckpt}",
        "--trainer.callbacks+=lightning_app.writer.DepthPredictionWriter",
        f"--trainer.callbacks.output_dir={out}", f"--trainer.default_root_dir={tmp_path}",
    )  # fmt: skip
    assert code == 0
    pngs = sorted(p for p in out.rglob("*.png") if not p.name.endswith("_preview.png"))
    assert len(pngs) == 12  # the synthetic test split (size 12)
    depth = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (48, 160) and depth.max() > 0
    assert (depth.astype(np.float64) / 256).max() <= 80.0 + 1e-6
    preview = cv2.imread(str(pngs[0].with_name(pngs[0].stem + "_preview.png")), cv2.IMREAD_UNCHANGED)
    # the map (48 x 160) with its colour bar and legend under it
    # the split has a ground truth: the prediction and the ground truth side by side (2 x 160 + a 2 px gap)
    assert preview.shape[1:] == (322, 3) and preview.shape[0] > 48 and preview.dtype == np.uint8
    assert not list(out.rglob("*.tmp"))  # atomic writes leave nothing behind


def test_resume_from_a_checkpoint(fitted, tmp_path):
    ckpt = next(p for p in _ckpts(fitted) if p.name == "last.ckpt")
    assert torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"] == 4
    out = tmp_path / "resumed"
    code = _cli("fit", "--config", "synthetic_street_10shot", TINY, "--trainer.max_steps=6",
                "--data.steps_per_epoch=2", f"--ckpt_path={ckpt}", f"--trainer.default_root_dir={out}",
                f"--data.subset_dir={fitted / 'subsets'}")  # fmt: skip
    assert code == 0
    last = next(p for p in _ckpts(out) if p.name == "last.ckpt")
    assert torch.load(last, map_location="cpu", weights_only=False)["global_step"] == 6


def test_fewshot_protocol_writes_the_table_and_skips_done_runs(tmp_path, capsys):
    args = ["fewshot", "--config", "synthetic_street", "--seeds", "1", "2", "--shots", "1", "10",
            "--out", str(tmp_path), TINY, "--trainer.max_steps=2", "--data.steps_per_epoch=1", *QUIET]  # fmt: skip
    assert main(args) == 0
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert sorted((r["regime"], r["seed"]) for r in rows) == [("10shot", "1"), ("10shot", "2"), ("1shot", "1"),
                                                               ("1shot", "2")]  # fmt: skip
    assert all(float(r["test/rmse_mm"]) > 0 for r in rows)
    table = (tmp_path / "results.md").read_text()
    assert "| 1-shot | 2 |" in table and "| 10-shot | 2 |" in table and "±" in table
    lists = sorted(p.name for p in (tmp_path / "subsets").glob("*.txt"))
    assert len(lists) == 4
    before = {p.name: p.read_text() for p in (tmp_path / "subsets").glob("*.txt")}
    capsys.readouterr()
    assert main(args) == 0
    assert capsys.readouterr().out.count("done already, skipped") == 4
    assert {p.name: p.read_text() for p in (tmp_path / "subsets").glob("*.txt")} == before


def test_summarize_mean_and_sample_std():
    rows = [{"regime": "1shot", "seed": str(s), "test/rmse_mm": str(v), "test/mae_mm": "1", "test/irmse_1km": "2",
             "test/imae_1km": "3"} for s, v in ((1, 1000.0), (2, 1200.0), (3, 1400.0))]  # fmt: skip
    assert "| 1-shot | 3 | 1200.0 ± 200.0 | 1.0 ± 0.0 | 2.00 ± 0.00 | 3.00 ± 0.00 |" in summarize(rows)


def test_subset_is_identical_for_the_same_seed(tmp_path):
    def keys(seed, folder):
        dm = DepthCompletionDataModule("synthetic", dataset_args={"kind": "indoor", "size": 30, "height": 24,
                                       "width": 32}, shots=10, subset_seed=seed, subset_dir=str(folder))  # fmt: skip
        dm.setup("fit")
        return dm.subset.train_keys, dm.subset.val_keys

    assert keys(3, tmp_path / "a") == keys(3, tmp_path / "b")
    assert keys(3, tmp_path / "a") != keys(4, tmp_path / "a")


def test_one_shot_has_no_validation_and_full_runs_validate_on_the_eval_split():
    dm = DepthCompletionDataModule("synthetic", dataset_args={"kind": "indoor", "size": 5, "height": 24, "width": 32},
                                   shots=1)  # fmt: skip
    dm.setup("fit")
    assert len(dm.train_set) == 1 and dm.val_dataloader() == []
    full = DepthCompletionDataModule("synthetic", dataset_args={"kind": "indoor", "size": 5, "height": 24,
                                     "width": 32}, val_limit=2)  # fmt: skip
    full.setup("fit")
    assert len(full.val_set) == 2


def test_datamodule_errors():
    with pytest.raises(ValueError, match="dataset must be one of"):
        DepthCompletionDataModule("cityscapes")
    with pytest.raises(ValueError, match="root is required for dataset='kitti'"):
        DepthCompletionDataModule("kitti")
    with pytest.raises(ValueError, match="either shots or one_sequence"):
        DepthCompletionDataModule("synthetic", shots=1, one_sequence=True)


def test_a_folder_whose_files_are_named_differently_trains_by_name_patterns(tmp_path):
    from lightning_app.commands.train import fit_options_error

    for sub in ("rgb", "sparse", "gt"):
        (tmp_path / sub).mkdir()
    for i in range(2):  # the NYU sample's naming: rgb_<n>.png and sync_depth_<n>.png, the sparse maps as <n>.png
        rows, cols = np.mgrid[0:24, 0:32]
        depth = np.round((2.0 + rows / 24 + cols / 32 + i) * 1000).astype(np.uint16)
        assert cv2.imwrite(str(tmp_path / "rgb" / f"rgb_{i:05d}.png"), np.full((24, 32, 3), 100 + i, np.uint8))
        assert cv2.imwrite(str(tmp_path / "gt" / f"sync_depth_{i:05d}.png"), depth)
        assert cv2.imwrite(str(tmp_path / "sparse" / f"{i:05d}.png"), np.where(cols % 3 == 0, depth, 0))
    args = {"depth_scale": 1000.0, "rgb_glob": "rgb_*", "gt_glob": "sync_depth_*"}
    dm = DepthCompletionDataModule("folder", root=str(tmp_path), dataset_args=args)
    train = dm.make_dataset("train")
    assert train.keys == ["00000", "00001"] and train[1]["gt"].max() > 3.0
    options = ["--data.dataset=folder", f"--data.root={tmp_path}", "--data.dataset_args.depth_scale=1000"]
    assert fit_options_error([*options, "--data.dataset_args.rgb_glob=rgb_*"]) is None
    message = fit_options_error([*options, "--data.dataset_args.rgb_globs=rgb_*"])
    assert "rgb_globs" in message and "rgb_glob" in message.replace("rgb_globs", "")


def test_prior_cache_and_flip_equivariance():
    ds = SyntheticDepthCompletion("indoor", size=2, height=24, width=32)
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ("image", "sparse", "gt", "relative")}
    batch["key"] = [ds[0]["key"], ds[1]["key"]]
    lit = OASISLitModule(d_max=10.0, prior_cache=8)
    flips = torch.tensor([True, False])
    flipped = lit._flip(batch, flips)
    p1, _ = lit._prior(flipped, flips)
    p2, _ = lit._prior(flipped, flips)
    assert lit._cache.misses == 2 and lit._cache.hits == 2 and torch.equal(p1, p2)
    ref, _ = lit.model.compute_prior(batch["sparse"][:1], batch["relative"][:1])
    torch.testing.assert_close(p1[:1], ref.flip(-1), atol=1e-4, rtol=1e-5)  # prior(flip(x)) = flip(prior(x))


def test_warmup_cosine_schedule():
    assert _warmup_cosine(0, 10, 100) == pytest.approx(0.1) and _warmup_cosine(9, 10, 100) == pytest.approx(1.0)
    assert _warmup_cosine(10, 10, 100) == pytest.approx(1.0) and _warmup_cosine(100, 10, 100) == pytest.approx(0.01)
    assert _warmup_cosine(55, 10, 100) == pytest.approx(0.505)


def test_complete_training_free_and_with_a_checkpoint(fitted, tmp_path):
    ds = SyntheticDepthCompletion("street", split="test", size=1, height=48, width=160)
    item = ds[0]
    img = (item["image"].permute(1, 2, 0).numpy()[:, :, ::-1] * 255).round().astype(np.uint8)
    cv2.imwrite(str(tmp_path / "rgb.png"), img)
    cv2.imwrite(str(tmp_path / "sparse.png"), np.round(item["sparse"][0].numpy() * 256).astype(np.uint16))
    np.save(tmp_path / "rel.npy", item["relative"][0].numpy())
    base = ["complete", "--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "sparse.png"),
            "--relative", str(tmp_path / "rel.npy")]  # fmt: skip
    assert main([*base, "--out", str(tmp_path / "free.png")]) == 0
    free = cv2.imread(str(tmp_path / "free.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256
    gt = item["gt"][0].numpy()
    valid = gt > 0
    assert np.abs(free - gt)[valid].mean() < 3.0 and (tmp_path / "free_preview.png").exists()
    ckpt = next(p for p in _ckpts(fitted) if p.name == "last.ckpt")
    assert main([*base, "--checkpoint", str(ckpt), "--out", str(tmp_path / "fit.png")]) == 0
    with pytest.raises(SystemExit):
        main([*base, "--out", str(tmp_path / "free.png")])  # exists, no --overwrite


@pytest.mark.skipif(sys.platform == "win32", reason="DDP on CPU via gloo")
def test_fit_with_two_cpu_processes(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "lightning_app.commands.cli", "fit", "--config", "synthetic_street_1shot", TINY,
           "--trainer.max_steps=2", "--data.steps_per_epoch=2", "--trainer.accelerator=cpu", "--trainer.devices=2",
           "--trainer.strategy=ddp", f"--trainer.default_root_dir={tmp_path}", *QUIET]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = next(p for p in _ckpts(tmp_path) if p.name == "last.ckpt")
    assert torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"] == 2


def _depth_folder(root: Path, frames: int = 2):
    ds = SyntheticDepthCompletion("street", split="test", size=frames, height=48, width=160)
    for sub in ("rgb", "sparse", "gt", "maps"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        item = ds[i]
        img = (item["image"].permute(1, 2, 0).numpy()[:, :, ::-1] * 255).round().astype(np.uint8)
        cv2.imwrite(str(root / "rgb" / f"f{i}.png"), img)
        for name in ("sparse", "gt"):
            cv2.imwrite(str(root / name / f"f{i}.png"), np.round(item[name][0].numpy() * 256).astype(np.uint16))
        np.save(root / "maps" / f"f{i}.npy", item["relative"][0].numpy())
    return ds


def test_evaluate_on_a_depth_folder(tmp_path, capsys):
    _depth_folder(tmp_path / "data")
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(tmp_path / "data"), "--relative", str(tmp_path / "data" / "maps"),
                 "--space", "disparity", "--out", str(out)]) == 0  # fmt: skip
    table = (out / "table.md").read_text()
    for method in ("nearest-neighbour fill", "Laplace interpolation", "Poisson prior (training-free)"):
        assert method in table and method in capsys.readouterr().out + table
    import json

    results = json.loads((out / "results.json").read_text())
    assert results["Poisson prior (training-free)"]["frames"] == 2
    assert results["Poisson prior (training-free)"]["rmse_m"] < results["aligned monocular map"]["rmse_m"]
    assert main(["evaluate", "--data", str(tmp_path / "data"), "--surrogate", "1.0", "--out", str(out)]) == 0


def test_a_custom_architecture_survives_a_checkpoint(tmp_path):
    import lightning.pytorch as pl

    from oasis_modules import OASISDC, HyperbolicAffinityRefiner, PoissonPrior, ResidualHead

    head = ResidualHead(features=(8, 16), d_max=10.0)
    refiner = HyperbolicAffinityRefiner(head.out_channels, kernel_sizes=(3, 5), iterations=2, d_max=10.0)
    model = OASISDC(PoissonPrior(space="depth", d_max=10.0), head, refiner, use_residual=True, d_max=10.0)
    lit = OASISLitModule(model=model)
    trainer = pl.Trainer(max_steps=0, logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(lit)
    path = tmp_path / "custom.ckpt"
    trainer.save_checkpoint(path)
    back = OASISLitModule.load_from_checkpoint(path, map_location="cpu")
    assert back.model.refiner.kernel_sizes == (3, 5) and back.model.prior.space == "depth"
    assert back.model.head.features == (8, 16)
    for a, b in zip(lit.state_dict().values(), back.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_a_checkpoint_of_the_older_architecture_is_refused_by_name(tmp_path):
    import lightning.pytorch as pl

    lit = OASISLitModule(d_max=80.0)
    lit.hparams["model_spec"] = {**lit.hparams["model_spec"], "version": 1}  # a version-1 spec: no "version" key
    del lit.hparams["model_spec"]["version"]
    trainer = pl.Trainer(max_steps=0, logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(lit)
    path = tmp_path / "old.ckpt"
    trainer.save_checkpoint(path)
    with pytest.raises(ValueError, match="architecture version 1, but this oasis-dc builds version 3"):
        OASISLitModule.load_from_checkpoint(path, map_location="cpu")


def test_a_version_2_checkpoint_keeps_the_decoder_features_it_was_trained_with(tmp_path):
    import lightning.pytorch as pl

    lit = OASISLitModule(d_max=80.0)
    assert lit.model.head.guidance == "encoder" and lit.hparams["model_spec"]["head"]["guidance"] == "encoder"
    spec = lit.hparams["model_spec"]
    old_head = {k: v for k, v in spec["head"].items() if k != "guidance"}
    lit.hparams["model_spec"] = {**spec, "version": 2, "head": old_head}
    trainer = pl.Trainer(max_steps=0, logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(lit)
    path = tmp_path / "v2.ckpt"
    trainer.save_checkpoint(path)  # as saved before the head's guidance was an option (the decoder's features)
    back = OASISLitModule.load_from_checkpoint(path, map_location="cpu")
    assert back.model.head.guidance == "decoder"
    for a, b in zip(lit.state_dict().values(), back.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def _perturb_gt_off_sparse(root: Path):
    """Rewrite gt/ with other values wherever sparse/ has no point (what a leak-free surrogate must never see)."""
    for path in sorted((root / "gt").glob("*.png")):
        gt = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        sparse = cv2.imread(str(root / "sparse" / path.name), cv2.IMREAD_UNCHANGED)
        off = (sparse == 0) & (gt > 0)
        gt[off] = np.clip(gt[off].astype(np.int64) * 3 // 2 + 256, 1, 65535).astype(np.uint16)
        cv2.imwrite(str(path), gt)
        assert off.sum() > 100


def test_evaluate_surrogate_is_the_library_recipe_and_leak_free(tmp_path):
    import json

    from lightning_app.commands.evaluate import _surrogate
    from lightning_app.evaluation import evaluate_dataset, method_table
    from oasis_modules.data import DepthFolder
    from oasis_modules.synthetic import surrogate_relative_map

    _depth_folder(tmp_path / "data")
    ds = DepthFolder(tmp_path / "data")
    cli_maps = [_surrogate(ds, 1.0)[i]["relative"] for i in range(len(ds))]
    for i, rel in enumerate(cli_maps):
        torch.testing.assert_close(rel, surrogate_relative_map(ds[i]["sparse"][None], 1.0, i)[0], rtol=0, atol=0)
    oracle = [_surrogate(ds, 1.0, "gt")[i]["relative"] for i in range(len(ds))]
    torch.testing.assert_close(
        oracle[0], surrogate_relative_map(ds[0]["sparse"][None], 1.0, 0, source="gt", gt=ds[0]["gt"][None])[0]
    )
    # the command's table is the library's table on the library's maps
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", str(tmp_path / "data"), "--surrogate", "1.0", "--out", str(out)]) == 0
    cli = json.loads((out / "results.json").read_text())
    assert "made from the sparse input (leak-free)" in (out / "table.md").read_text()
    lib = evaluate_dataset(_surrogate(ds, 1.0), method_table(80.0, "disparity"))
    for name in ("aligned monocular map", "Poisson prior (training-free)"):
        assert cli[name]["rmse_m"] == pytest.approx(lib[name]["rmse_m"], rel=1e-6)
    # changing the ground truth off the sparse points leaves the default map as it was, and changes the oracle's
    gt0, sparse0 = ds[0]["gt"], ds[0]["sparse"]  # the folder is read lazily: keep the first frame as it was
    _perturb_gt_off_sparse(tmp_path / "data")
    moved = DepthFolder(tmp_path / "data")
    assert not torch.equal(moved[0]["gt"], gt0) and torch.equal(moved[0]["sparse"], sparse0)
    for i, rel in enumerate(cli_maps):
        assert torch.equal(_surrogate(moved, 1.0)[i]["relative"], rel)
    assert not torch.allclose(_surrogate(moved, 1.0, "gt")[0]["relative"], oracle[0])


def test_evaluate_oracle_surrogate_is_labelled(tmp_path, capsys):
    import json

    _depth_folder(tmp_path / "data")
    out = tmp_path / "eval"
    args = ["evaluate", "--data", str(tmp_path / "data"), "--surrogate", "1.0", "--out", str(out)]
    assert main([*args, "--surrogate-source", "gt"]) == 0
    table = (out / "table.md").read_text()
    assert "ORACLE" in table and "upper bound" in table and "ORACLE" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert "Poisson prior (training-free) [oracle structure]" in results
    assert "aligned monocular map [oracle structure]" in results and "Poisson prior (training-free)" not in results
    assert "Laplace interpolation" in results  # the classical fills do not read the map: not relabelled
    assert "| 1.00 |" in table  # the ratio column still refers to the (oracle) prior
    with pytest.raises(SystemExit):
        main(["evaluate", "--data", str(tmp_path / "data"), "--surrogate-source", "gt", "--out", str(out)])


# --------------------------------------------------------------------------------------- the user's first hour
@pytest.fixture
def not_checkpoints(tmp_path):
    """A Depth Anything-style state dict, random bytes, and a missing file: none is a checkpoint of oasis-dc fit."""
    torch.save({"pretrained.blocks.0.weight": torch.zeros(2), "depth_head.bias": torch.zeros(1)}, tmp_path / "da.pth")
    (tmp_path / "garbage.ckpt").write_bytes(np.random.default_rng(0).bytes(4096))
    return {
        "da.pth": "a state dict of 2 tensors in the layout of Depth Anything V2 weights",
        "garbage.ckpt": "could not be read as a PyTorch checkpoint",
        "missing.ckpt": "does not exist or is not a file",
    }


@pytest.mark.parametrize("command", ["fit", "validate", "test", "predict"])
def test_a_ckpt_path_that_is_no_fit_checkpoint_is_one_line_before_any_trainer(tmp_path, capsys, command,
                                                                               not_checkpoints):  # fmt: skip
    runs = tmp_path / "runs"
    lines = {}
    for name, what in not_checkpoints.items():
        code = main([command, "--config", "synthetic_street_1shot", TINY, f"--ckpt_path={tmp_path / name}",
                     f"--trainer.default_root_dir={runs}"])  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert err[0].startswith(f"oasis-dc {command}: error: --ckpt_path") and name in err[0] and what in err[0]
        assert "weights_only" not in err[0] and "KeyError" not in err[0]
        lines[name] = err[0]
    assert "not a checkpoint of `oasis-dc fit`" in lines["da.pth"] and "precompute-mde --weights" in lines["da.pth"]
    assert not runs.exists()  # no lightning_logs/version_N, no config.yaml: refused before the Trainer
    with pytest.raises(ValueError, match="--ckpt_path"):
        main([command, "--config", "synthetic_street_1shot", TINY, f"--ckpt_path={tmp_path / 'da.pth'}", "--debug"])


def test_a_ckpt_path_of_oasis_dc_fit_still_passes(fitted):
    from lightning_app.checkpoint_io import check_ckpt_path

    check_ckpt_path(next(p for p in _ckpts(fitted) if p.name == "last.ckpt"))
    for name in (None, "last", "best"):  # Lightning resolves these itself
        check_ckpt_path(name)


_ROLES = re.compile(r":(class|func|data|meth|attr|mod|obj|ref|paramref|exc):`")


@pytest.mark.parametrize("command", ["fit", "validate", "test", "predict"])
def test_the_help_of_the_lightning_commands_has_no_rest_markup(capsys, command):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    text = capsys.readouterr().out
    assert exit_info.value.code == 0 and "--model.anchor_filter" in text and "--trainer.max_steps" in text
    assert "``" not in text and not _ROLES.search(text), [line for line in text.splitlines() if "`" in line][:5]
    # the docstrings' words are kept
    flat = " ".join(text.split())
    assert "None builds OASISDC(d_max=d_max)" in flat and "give the model a TrustedAnchors" in flat


def test_plain_text_of_rest_markup():
    from lightning_app.commands._help import plain_text

    assert (
        plain_text(":class:`~oasis_modules.TrustedAnchors` and :func:`model_spec`") == "TrustedAnchors and model_spec"
    )
    assert plain_text("after :data:`MAX_SKIPPED_IN_A_ROW` steps, ``None``") == "after MAX_SKIPPED_IN_A_ROW steps, None"
    assert plain_text(":paramref:`~lightning.pytorch.trainer.trainer.Trainer.callbacks`") == "callbacks"
    assert plain_text(":ref:`the CLI docs <lightning-cli>`, :py:meth:`a.b`") == "the CLI docs, a.b"
    assert (
        plain_text("`Semantics <https://x.org/a.html#id3>`_ and `N`") == "Semantics (https://x.org/a.html#id3) and `N`"
    )


_NOISE = ("litlogger", "LeafSpec", "Total length of `list` across ranks is zero", "The dirpath has changed")


def test_a_tiny_run_is_free_of_harmless_lightning_noise(tmp_path):
    # fit a 1-shot (an empty validation list), then validate and predict from its checkpoint in another folder
    script = (
        "import sys\n"
        "from lightning_app.commands.cli import main\n"
        "tiny, root = sys.argv[1], sys.argv[2]\n"
        "q = ['--trainer.enable_progress_bar=false', '--trainer.enable_model_summary=false']\n"
        "base = ['--config', 'synthetic_street_1shot', tiny, *q]\n"
        "assert main(['fit', *base, '--trainer.max_steps=2', '--data.steps_per_epoch=2',\n"
        "             '--trainer.log_every_n_steps=1', f'--trainer.default_root_dir={root}/fit']) == 0\n"
        "ckpt = f'{root}/fit/lightning_logs/version_0/checkpoints/last.ckpt'\n"
        "for command in ('validate', 'predict'):\n"
        "    assert main([command, *base, f'--ckpt_path={ckpt}', f'--trainer.default_root_dir={root}/eval']) == 0\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", script, TINY, str(tmp_path)], capture_output=True, text=True,
                          timeout=600, env=env, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Restoring states from the checkpoint" in proc.stderr  # Lightning's own lines are still there
    assert not [n for n in _NOISE if n in proc.stderr], proc.stderr[-3000:]


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        (["--config", "synthetic_street_1shot", "--data.dataset_args={hieght: 3}"],
         "--data.dataset_args of dataset 'synthetic' has 'hieght', which SyntheticDepthCompletion does not take "
         "(did you mean 'height'?)"),
        (["--config", "synthetic_street_1shot", "--data.dataset_args.widht=3"], "(did you mean 'width'?)"),
        (["--config", "kitti_1shot", "--data.dataset_args={raw_rot: /x}"],
         "--data.dataset_args of dataset 'kitti' has 'raw_rot', which KITTIDepthCompletion does not take "
         "(did you mean 'raw_root'?)"),
        (["--config", "synthetic_street_1shot", "--data.dataset_args={height: abc}"],
         "--data.dataset_args of dataset 'synthetic': height='abc' is not a valid height (expected int | None)"),
    ],
)  # fmt: skip
def test_a_dataset_args_typo_is_one_short_line_naming_the_dataset(capsys, options, expected):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", *options, "--print_config"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and expected in err[0], err
    assert "Subtypes" not in err[0] and "NoneType" not in err[0] and len(err[0]) < 400


def test_a_section_or_dataset_args_that_is_no_mapping_is_one_short_line(tmp_path, capsys):
    from lightning_app.commands.cli import main as cli_main

    (tmp_path / "bad.yaml").write_text("model: [1, 2]\n")
    base = ["fit", "--config", "synthetic_street_1shot", f"--trainer.default_root_dir={tmp_path / 'runs'}"]
    assert cli_main([*base, "--config", str(tmp_path / "bad.yaml")]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert "`model:` (--model.*) must be a mapping of options" in err and "got the list '[1, 2]'" in err, err
    with pytest.raises(SystemExit) as exit_info:
        cli_main([*base, "--data.dataset_args=notamapping"])
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and "--data.dataset_args must be a mapping" in err, err
    assert "got the str 'notamapping'" in err and "Subtypes" not in err and len(err) < 300, err
    assert not (tmp_path / "runs").exists()  # refused before any Trainer made a run folder


def test_a_dataset_args_typo_in_a_yaml_config_names_the_dataset(tmp_path, capsys):
    (tmp_path / "mine.yaml").write_text("data:\n  dataset: nyu\n  root: /data/nyu\n  dataset_args: {num_sample: 3}\n")
    with pytest.raises(SystemExit):
        main(["fit", "--config", "synthetic_street_1shot", "--config", str(tmp_path / "mine.yaml"), "--print_config"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset 'nyu'" in err[0] and "did you mean 'num_samples'?" in err[0], err


# --------------------------------------------------------------------------------------- the help screens
def _class_help(capsys, option: str, name: str) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", option, name])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def _option_helps(text: str, prefix: str) -> dict[str, str]:
    """``{key: its help}`` of the options ``--<prefix>.<key>`` of a help screen (help lines joined)."""
    helps: dict[str, str] = {}
    key = None
    for line in text.splitlines():
        match = re.match(rf"  --{re.escape(prefix)}\.(\w+)\b", line)
        if match:
            key = match[1]
            rest = line[match.end() :].split("  ", 1)  # a help that starts on the option's line
            helps[key] = rest[1].strip() if len(rest) > 1 else ""
        elif key is not None and line.startswith(" " * 10):
            helps[key] = f"{helps[key]} {line.strip()}".strip()
        else:
            key = None
    return helps


@pytest.mark.parametrize(
    ("option", "name"),
    [
        ("--data.dataset_args.help", "SyntheticArgs"),
        ("--data.dataset_args.help", "KITTIArgs"),
        ("--data.dataset_args.help", "NYUArgs"),
        ("--data.dataset_args.help", "FolderArgs"),
        ("--model.model.help", "OASISDC"),
        ("--trainer.callbacks.help", "MetricsProgressBar"),
        ("--trainer.callbacks.help", "DepthPredictionWriter"),
    ],
)
def test_the_class_help_screens_have_no_rest_markup(capsys, option, name):
    text = _class_help(capsys, option, name)
    assert f"Help for {option}=" in text and name in text
    assert "``" not in text and not _ROLES.search(text), [line for line in text.splitlines() if "`" in line][:5]


@pytest.mark.parametrize("name", ["SyntheticArgs", "KITTIArgs", "NYUArgs", "FolderArgs"])
def test_every_dataset_args_key_has_help_and_its_default(capsys, name):
    import lightning_app.datamodule as datamodule

    typed_dict = getattr(datamodule, name)
    helps = _option_helps(_class_help(capsys, "--data.dataset_args.help", name), "data.dataset_args")
    assert sorted(helps) == sorted(typed_dict.__annotations__)
    for key, text in helps.items():  # words before jsonargparse's "(type: ...)"
        assert not text.startswith("(type:") and len(text.split("(type:")[0].split()) >= 2, (key, text)
    flat = {k: " ".join(v.split()) for k, v in helps.items()}
    expected = {
        "SyntheticArgs": ("size", "Default: 20 for training, 5 for validation, test and predict."),
        "KITTIArgs": ("crop_size", "Default: [352, 1216]."),
        "NYUArgs": ("num_samples", "Default: 500."),
        "FolderArgs": ("rgb_dir", "Default: rgb."),
    }[name]
    assert expected[1] in flat[expected[0]], flat[expected[0]]


def test_the_dataset_args_help_names_only_keys_a_dataset_takes(capsys):
    from lightning_app.datamodule import FolderArgs, KITTIArgs, NYUArgs, SyntheticArgs

    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    flat = " ".join(capsys.readouterr().out.split())
    listed = re.search(r"keyword arguments for the dataset class \(([^;)]*)", flat)
    assert listed is not None, flat[:500]
    known = set().union(*(t.__annotations__ for t in (SyntheticArgs, KITTIArgs, NYUArgs, FolderArgs)))
    names = [n.strip() for n in listed[1].split(",") if n.strip() not in ("...", "")]
    assert "crop_size" in names and not set(names) - known, names


@pytest.mark.parametrize(
    ("options", "named"),
    [
        (["--data.root", "{missing}"], "--data.root '{missing}' does not exist; expected the KITTI depth root"),
        (["--data.root", "{folder}", "--data.relative", "rel"], "--data.relative 'rel' does not exist; expected a "
         "folder of relative maps"),
        (["--data.root", "{folder}", "--data.relative", "{folder}", "--data.dataset_args.raw_root", "{missing}"],
         "--data.dataset_args.raw_root '{missing}' does not exist"),
        (["--data.root", "{file}"], "--data.root '{file}' is a file, not a folder"),
    ],
)  # fmt: skip
@pytest.mark.parametrize("command", ["fit", "validate"])
def test_a_missing_data_path_is_one_line_naming_the_option_before_any_trainer(tmp_path, capsys, monkeypatch,
                                                                              command, options, named):  # fmt: skip
    monkeypatch.chdir(tmp_path)
    places = {"missing": str(tmp_path / "no_kitti"), "folder": str(tmp_path), "file": str(tmp_path / "a.txt")}
    (tmp_path / "a.txt").write_text("x")
    runs = tmp_path / "runs"
    argv = [command, "--config", "kitti_1shot", *[o.format(**places) for o in options],
            f"--trainer.default_root_dir={runs}"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"oasis-dc {command}: error: {named.format(**places)}"), err
    assert not runs.exists() and not (tmp_path / "lightning_logs").exists()  # no version_N: before the Trainer


def test_predict_without_a_ckpt_path_warns_in_one_line_first(fitted, tmp_path, capsys):
    from lightning_app.commands.train import untrained_warning

    base = ["predict", "--config", "synthetic_street_1shot", TINY, "--trainer.limit_predict_batches=1",
            "--writer.preview=false"]  # fmt: skip
    assert _cli(*base, f"--trainer.default_root_dir={tmp_path / 'untrained'}") == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "--ckpt_path" in line]
    assert err == [untrained_warning(None)] and err[0].startswith("oasis-dc predict: warning: no --ckpt_path: ")
    assert "untrained model" in err[0]
    ckpt = next(p for p in _ckpts(fitted) if p.name == "last.ckpt")
    assert _cli(*base, f"--ckpt_path={ckpt}", f"--trainer.default_root_dir={tmp_path / 'trained'}") == 0
    assert "no --ckpt_path" not in capsys.readouterr().err and untrained_warning(ckpt) is None
    with pytest.raises(SystemExit):
        main(["predict", "--help"])
    assert "predict runs the untrained model" in " ".join(capsys.readouterr().out.split())


def test_a_resumed_fit_reports_the_score_of_the_best_checkpoint_it_inherited(fitted, tmp_path):
    from types import SimpleNamespace

    from lightning.pytorch.callbacks import ModelCheckpoint

    from lightning_app.callbacks import checkpoint_summary

    best = next(p for p in _ckpts(fitted) if p.name.startswith("best-"))
    state = next(v for k, v in torch.load(best, map_location="cpu", weights_only=False)["callbacks"].items()
                 if k.startswith("ModelCheckpoint") and v.get("monitor") == "val/rmse_mm")  # fmt: skip
    inherited = ModelCheckpoint(monitor="val/rmse_mm")
    inherited.best_model_path = str(best)  # what Lightning reloads when the run folder changed: no score
    line = checkpoint_summary(SimpleNamespace(checkpoint_callbacks=[inherited]))[0]
    assert line == f"best checkpoint (val/rmse_mm = {float(state['best_model_score']):.6g}): {best}"
    torch.save({"state_dict": {}}, tmp_path / "bare.ckpt")
    inherited.best_model_path = str(tmp_path / "bare.ckpt")
    line = checkpoint_summary(SimpleNamespace(checkpoint_callbacks=[inherited]))[0]
    assert line == f"best checkpoint (val/rmse_mm = (not recorded in the checkpoint)): {tmp_path / 'bare.ckpt'}"


def test_validate_and_test_print_their_metrics_rounded(fitted, tmp_path, capsys):
    from lightning_app.evaluation import metrics_table

    assert metrics_table({"test/rmse_mm": 1537.6268310546875, "test/imae_1km": 3.14159}, "test").splitlines() == [
        "test metric     value",
        "test/imae_1km    3.14",
        "test/rmse_mm   1537.6  (1.538 m)",
    ]
    ckpt = next(p for p in _ckpts(fitted) if p.name == "last.ckpt")
    base = ["--config", "synthetic_street_10shot", TINY, f"--ckpt_path={ckpt}",
            f"--trainer.default_root_dir={tmp_path}", f"--data.subset_dir={fitted / 'subsets'}",
            "--trainer.limit_val_batches=1", "--trainer.limit_test_batches=1"]  # fmt: skip
    for command, stage in (("validate", "val"), ("test", "test")):
        assert _cli(command, *base) == 0
        out = capsys.readouterr().out
        rmse = re.search(rf"^{stage}/rmse_mm +(\d+\.\d) +\((\d+\.\d{{3}}) m\)$", out, re.MULTILINE)
        assert rmse is not None and f"{stage} metric" in out, out
        assert "DataLoader 0" not in out and not re.search(r"\d{3,}\.\d{3,}", out), out  # no 1537.6268...
        assert float(rmse[2]) == pytest.approx(float(rmse[1]) / 1000, abs=5e-4)
    assert _cli("test", *base, "--verbose=true") == 0
    assert "DataLoader 0" in capsys.readouterr().out  # Lightning's own table when asked for


# --------------------------------------------------------------------------------------- refused before any Trainer


def test_an_empty_ckpt_path_says_it_is_an_empty_file(tmp_path, capsys):
    (tmp_path / "empty.ckpt").write_bytes(b"")
    runs = tmp_path / "runs"
    code = main(["fit", "--config", "synthetic_street_1shot", TINY, f"--ckpt_path={tmp_path / 'empty.ckpt'}",
                 f"--trainer.default_root_dir={runs}"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("oasis-dc fit: error: --ckpt_path") and "empty.ckpt" in err[0], err
    assert "an empty file" in err[0] and "no reason given" not in err[0] and not runs.exists()


@pytest.mark.parametrize("shots", ["0", "-3"])
def test_data_shots_under_one_is_refused_before_any_trainer(tmp_path, capsys, monkeypatch, shots):
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    with pytest.raises(SystemExit) as exit_info:  # refused by its type (PositiveInt) while the options are parsed
        main(["fit", "--config", "synthetic_street_1shot", TINY, f"--data.shots={shots}",
              f"--trainer.default_root_dir={runs}"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1, err
    assert err[0].startswith(f"oasis-dc fit: error: --data.shots: expected PositiveInt or null, got {shots} "), err
    assert err[0].endswith("(oasis-dc fit --help lists the options)") and "Subtypes" not in err[0], err
    assert not runs.exists() and not (tmp_path / "lightning_logs").exists()  # no version_N: before the Trainer


@pytest.mark.parametrize("command", ["fit", "validate", "test", "predict"])
def test_every_lightning_command_reports_a_bad_option_in_one_line(tmp_path, capsys, command):
    import jsonargparse

    error = jsonargparse.ArgumentParser.error
    for option, named in (("--data.batch_size=0", "--data.batch_size: Not of type PositiveInt"),
                          ("--trainer.max_stepz=2", "(did you mean --trainer.max_steps?)")):  # fmt: skip
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--config", "synthetic_street_1shot", option, f"--trainer.default_root_dir={tmp_path}"])
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_info.value.code == 2 and len(err) == 1 and named in err[0], err
        assert err[0].startswith(f"oasis-dc {command}: error: ")
        assert err[0].endswith(f"(oasis-dc {command} --help lists the options)"), err
    assert jsonargparse.ArgumentParser.error is error  # the commands' own parser class: no library method replaced
    plain = jsonargparse.ArgumentParser(exit_on_error=False)
    with pytest.raises(jsonargparse.ArgumentError, match="unrecognized arguments"):
        plain.parse_args(["--nothing=1"])


def test_one_line_parse_errors_of_jsonargparse_messages():
    from lightning_app.commands._parse_errors import one_line_parse_error

    union = ('Parser key "data.shots":\n  Does not validate against any of the Union subtypes\n  Subtypes: [<class '
             "'jsonargparse.typing.PositiveInt'>, <class 'NoneType'>]\n  Errors:\n    - Not of type PositiveInt: does "
             "not conform to restriction v>0\n    - Expected a <class 'NoneType'>\n  Given value type: <class 'str'>\n"
             "  Given value: 0")  # fmt: skip
    assert one_line_parse_error(union, []) == (
        "--data.shots: expected PositiveInt or null, got 0 "
        "(Not of type PositiveInt: does not conform to restriction v>0)"
    )
    literal = "Parser key \"model.schedule\":\n  Expected a typing.Literal['onecycle', 'cosine']. Got value: linear"
    assert one_line_parse_error(literal, []) == (
        "--model.schedule: Expected a typing.Literal['onecycle', 'cosine']. Got value: linear"
    )


def test_the_options_check_of_fewshot_builds_and_seeds_nothing(tmp_path):
    from lightning_app.commands.train import fit_options_error

    base = ["--config", str(ROOT / "lightning_app/configs/synthetic_street_1shot.yaml"), TINY]
    state = torch.random.get_rng_state()
    assert fit_options_error([*base, f"--trainer.default_root_dir={tmp_path / 'runs'}"]) is None
    assert torch.equal(torch.random.get_rng_state(), state) and not (tmp_path / "runs").exists()
    assert fit_options_error([*base, "--data.shots=0"]).startswith("--data.shots: expected PositiveInt or null, got 0")
    assert fit_options_error([*base, "--trainer.max_stepz=2"]) == (
        "unrecognized arguments: --trainer.max_stepz=2 (did you mean --trainer.max_steps?)"
    )
