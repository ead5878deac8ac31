"""Issue 13, the tensor API and training: every bad input a named error, nothing poisoned, no silent wrong answer.

Each test reproduces one case of the issue (the file readers are in tests/test_robustness_io.py, the weights and
checkpoints in tests/test_robustness_weights.py); docs/robustness.md lists the classes and what each gets.
"""

from __future__ import annotations

import re
import warnings

import lightning.pytorch as pl
import pytest
import torch

from oasis_modules import OASISDC, PoissonPrior, ResidualHead, align_scale_shift, poisson_prior


def _scene(b: int = 1, h: int = 16, w: int = 20, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    depth = 2.0 + 8.0 * torch.rand(b, 1, h, w, generator=g)
    sparse = torch.zeros_like(depth)
    sparse[..., ::3, ::3] = depth[..., ::3, ::3]
    return depth, sparse


# ---------------------------------------------------------------- 1: a non-finite image


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_image_is_named(value):
    depth, sparse = _scene()
    image = torch.rand(1, 3, 16, 20)
    image[0, 1, 4, 4] = value
    with pytest.raises(ValueError, match=r"image must be finite everywhere, but it holds 1 NaN or infinite"):
        OASISDC(d_max=20.0)(image, sparse, 1 / depth)
    with pytest.raises(ValueError, match=r"image must be finite everywhere"):
        ResidualHead(3, d_max=20.0)(image, depth, depth, sparse > 0)


def test_the_public_stages_check_their_inputs_as_forward_does():
    depth, sparse = _scene()
    model = OASISDC(d_max=20.0)
    prior, guide = model.compute_prior(model.filter_anchors(sparse), 1 / depth)
    image = torch.rand(1, 3, 16, 20)
    bad = image.clone()
    bad[0, 2, 5, 5] = float("nan")
    with pytest.raises(ValueError, match=r"^image must be finite everywhere, but it holds 1 NaN"):
        model.refine_prior(bad, sparse, prior, guide)
    for name in ("prior", "guide"):
        maps = {"prior": prior.clone(), "guide": guide.clone()}
        maps[name][0, 0, 3, 3] = float("inf")
        with pytest.raises(ValueError, match=f"^{name} must be finite everywhere"):
            model.refine_prior(image, sparse, maps["prior"], maps["guide"])
    with pytest.raises(ValueError, match=r"guide must have the batch size and spatial size of image"):
        model.refine_prior(image, sparse, prior, guide[..., :-1])
    # compute_prior without the alignment: the user's relative is named, never the internal guide
    nan_relative = (1 / depth).clone()
    nan_relative[0, 0, 7, 7] = float("nan")
    with pytest.raises(ValueError, match=r"^relative must be finite everywhere, but it holds 1 NaN"):
        OASISDC(d_max=20.0, use_scale=False).compute_prior(sparse, nan_relative)
    with pytest.raises(ValueError, match=r"^relative must be finite"):
        model.compute_prior(sparse, nan_relative)
    assert torch.isfinite(model.refine_prior(image, sparse, prior, guide).depth).all()


def test_the_refiner_alone_refuses_non_finite_features():
    from oasis_modules import HyperbolicAffinityRefiner

    refiner = HyperbolicAffinityRefiner(4, kernel_sizes=(3,), iterations=2, d_max=20.0)
    features, init = torch.randn(1, 4, 8, 8), torch.full((1, 1, 8, 8), 5.0)
    features[0, 1, 2, 2] = float("nan")
    with pytest.raises(ValueError, match=r"^features must be finite everywhere, but it holds 1 NaN"):
        refiner(features, init, torch.zeros_like(init))


def test_an_image_outside_0_1_is_refused(monkeypatch):
    from oasis_modules import _policy

    depth, sparse = _scene()
    image = torch.rand(1, 3, 16, 20)
    model = OASISDC(d_max=20.0)
    prior, guide = model.compute_prior(model.filter_anchors(sparse), 1 / depth)
    eight_bit = r"^image must be in \[0, 1\], but \d+ value\(s\) lie outside it .*it looks like 8-bit values"
    for run in (
        lambda x: model(x, sparse, 1 / depth),
        lambda x: model.refine_prior(x, sparse, prior, guide),
        lambda x: ResidualHead(3, d_max=20.0)(x, depth, depth, sparse > 0),
    ):
        with pytest.raises(ValueError, match=eight_bit):
            run(image * 255)
        with pytest.raises(ValueError, match=r"^image must be in \[0, 1\], but 3 value\(s\) lie outside it"):
            run(torch.where(torch.arange(320).view(1, 1, 16, 20) == 7, -0.5, image))  # one pixel, 3 channels
        run(image.clamp(0, 1) * 1.0005)  # the rounding of a resize: within the slack
    # while compiling or capturing (sync_free), no host read runs: the check is skipped, not a graph break
    monkeypatch.setattr(_policy, "host_reads_allowed", lambda device: False)
    OASISDC(d_max=20.0, sync_free=True)(image * 255, sparse, 1 / depth)


class _Frames(torch.utils.data.Dataset):
    """Four frames; frame ``bad`` has one NaN pixel in its image."""

    def __init__(self, bad: str | None = "f1"):
        self.bad = bad

    def __len__(self):
        return 4

    def __getitem__(self, i):
        depth, sparse = _scene(1, 24, 32, seed=i)
        image = torch.rand(3, 24, 32, generator=torch.Generator().manual_seed(i))
        if f"f{i}" == self.bad:
            image[0, 3, 3] = float("nan")
        return {"image": image, "sparse": sparse[0], "gt": depth[0], "relative": 1 / depth[0], "key": f"f{i}"}


def _fit(module, data, steps=4):
    trainer = pl.Trainer(
        max_steps=steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    loader = torch.utils.data.DataLoader(data, batch_size=1, shuffle=False)
    trainer.fit(module, loader)


def test_training_skips_a_non_finite_frame_and_never_writes_nan_weights():
    from lightning_app.module import OASISLitModule

    module = OASISLitModule(d_max=20.0, lr=1e-2, schedule="constant", hflip=False)
    before = {k: v.clone() for k, v in module.model.state_dict().items()}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _fit(module, _Frames("f1"))
    skipped = [str(w.message) for w in caught if "the step is skipped" in str(w.message)]
    assert len(skipped) == 1 and "frame(s) ['f1']" in skipped[0] and "image must be finite" in skipped[0]
    state = module.model.state_dict()
    assert all(bool(torch.isfinite(v).all()) for v in state.values() if v.is_floating_point())
    assert any(not torch.equal(before[k], v) for k, v in state.items())  # the good frames did train


def test_training_stops_on_a_bad_frame_when_asked():
    from lightning_app.module import OASISLitModule

    module = OASISLitModule(d_max=20.0, schedule="constant", hflip=False, bad_frames="stop")
    with pytest.raises(ValueError, match=r"frame\(s\) \['f1'\]: image must be finite.* \(bad_frames='stop'"):
        _fit(module, _Frames("f1"))
    with pytest.raises(ValueError, match="bad_frames must be one of"):
        OASISLitModule(d_max=20.0, bad_frames="ignore")


def test_a_frame_the_prior_refuses_is_named_in_training_and_evaluation():
    from lightning_app.module import OASISLitModule

    depth, sparse = _scene(2, 24, 32)
    sparse[1] = 0.0
    sparse[1, 0, 5, 5] = 3.0  # one LiDAR point: too few to align
    batch = {"image": torch.rand(2, 3, 24, 32), "sparse": sparse, "gt": depth, "relative": 1 / depth,
             "key": ["good", "above_the_top_beam"]}  # fmt: skip
    module = OASISLitModule(d_max=20.0, hflip=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert module.training_step(batch, 0) is None
    assert any("['good', 'above_the_top_beam']" in str(w.message) for w in caught)
    names = r"val, frame\(s\) \['good', 'above_the_top_beam'\]"
    with pytest.raises(ValueError, match=names + ": PoissonPrior: align_scale_shift"):
        module.validation_step(batch, 0)


def test_a_run_of_skipped_steps_stops():
    from lightning_app.module import MAX_SKIPPED_IN_A_ROW, OASISLitModule

    class _AllBad(_Frames):
        def __getitem__(self, i):
            item = super().__getitem__(i)
            item["image"][0, 0, 0] = float("nan")
            return item

    module = OASISLitModule(d_max=20.0, hflip=False)
    with (
        pytest.raises(RuntimeError, match=f"{MAX_SKIPPED_IN_A_ROW} training steps in a row were skipped"),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        _fit(module, _AllBad(None), steps=MAX_SKIPPED_IN_A_ROW + 2)


def test_a_gradient_that_is_never_finite_stops_the_run():
    from lightning_app.module import MAX_SKIPPED_IN_A_ROW, OASISLitModule

    module = OASISLitModule(d_max=20.0, hflip=False)
    weight = module.model.head.encoder[0][0].weight
    weight.register_hook(lambda grad: torch.full_like(grad, float("nan")))  # every step: a NaN gradient, finite loss
    before = weight.detach().clone()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(RuntimeError, match=rf"{MAX_SKIPPED_IN_A_ROW} training steps in a row were skipped, the "
                           r"last: training step \d+, frame\(s\) \['f\d'\]: the gradient is not finite"):  # fmt: skip
            _fit(module, _Frames(None), steps=MAX_SKIPPED_IN_A_ROW + 5)
    skipped = [w for w in caught if "the gradient is not finite" in str(w.message)]
    assert len(skipped) == MAX_SKIPPED_IN_A_ROW - 1
    assert torch.equal(weight.detach(), before)  # no step was taken


def test_a_good_step_ends_a_run_of_skipped_steps():
    from lightning_app.module import MAX_SKIPPED_IN_A_ROW, OASISLitModule

    module = OASISLitModule(d_max=20.0, hflip=False)
    calls = {"n": 0}

    def every_other(grad):  # NaN on odd steps: never 10 in a row, so the run finishes
        calls["n"] += 1
        return torch.full_like(grad, float("nan")) if calls["n"] % 2 else grad

    module.model.head.encoder[0][0].weight.register_hook(every_other)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _fit(module, _Frames(None), steps=2 * MAX_SKIPPED_IN_A_ROW + 2)
    assert calls["n"] == 2 * MAX_SKIPPED_IN_A_ROW + 2


# ---------------------------------------------------------------- 2: any finite scale of the relative map


@pytest.mark.parametrize("factor", [1e19, 1e-30])
def test_prior_with_an_extreme_relative_scale(factor):
    depth, sparse = _scene()
    ref = PoissonPrior(d_max=20.0)(1 / depth, sparse)
    torch.testing.assert_close(PoissonPrior(d_max=20.0)(factor / depth, sparse), ref, rtol=1e-4, atol=1e-4)


def test_constant_relative_map_is_degenerate():
    depth, sparse = _scene()
    with pytest.raises(ValueError, match=r"relative is constant over the anchors of sample\(s\) \[0\]"):
        PoissonPrior(d_max=20.0)(torch.full_like(depth, 1e20), sparse)


# ---------------------------------------------------------------- 3: a residual that overflows is never "converged"


def _disagreeing(h: int = 16, w: int = 20):
    """A guide and anchors that disagree (a tilted plane against a bumpy one): the solve has a real correction."""
    depth, sparse = _scene(1, h, w)
    guide = 3.0 + torch.linspace(0.0, 4.0, w).expand(1, 1, h, w)
    return guide.contiguous(), sparse


@pytest.mark.parametrize("factor", [1e20, 1e30])
def test_a_huge_guide_converges_or_says_so(factor):
    guide, sparse = _disagreeing()
    ref, ref_info = poisson_prior(guide, sparse, return_info=True)
    assert float((ref - guide).abs().max()) > 1.0  # far from the guide: without the unit scaling, no fit at 1e20
    assert int(ref_info.iterations) > 0
    for sync_free in (False, True):
        kwargs = {"max_iter": 40} if sync_free else {}
        out, info = poisson_prior(guide * factor, sparse * factor, return_info=True, sync_free=sync_free, **kwargs)
        assert bool(info.converged.all()) and bool(torch.isfinite(info.residual).all())
        assert int(info.iterations) > 0
        torch.testing.assert_close(out / factor, ref, rtol=1e-4, atol=1e-4)


def test_an_anchor_of_1e30_is_solved_at_unit_scale():
    guide, sparse = _disagreeing()
    sparse[0, 0, 7, 7] = 1e30  # without d_max an anchor: the prior passes through it
    ref = poisson_prior(guide.double(), sparse.double())  # the same problem where no norm can overflow
    for sync_free in (False, True):
        kwargs = {"max_iter": 40} if sync_free else {}
        out, info = poisson_prior(guide, sparse, return_info=True, sync_free=sync_free, **kwargs)
        assert bool(torch.isfinite(out).all()) and bool(torch.isfinite(info.residual).all())
        assert bool(info.converged.all()) and int(info.iterations) > 0
        assert out[0, 0, 7, 7] == sparse[0, 0, 7, 7]  # exactly the anchor (1e30 in float32)
        torch.testing.assert_close(out.double(), ref, rtol=1e-4, atol=1e-3)


# ---------------------------------------------------------------- 4: anchors outside (MIN_DEPTH, d_max]


def test_anchors_out_of_range_are_missing_and_the_prior_stays_in_range():
    depth, sparse = _scene()
    ref = PoissonPrior(d_max=20.0)(1 / depth, sparse)
    for where, value in (((7, 7), 500.0), ((0, 1), 1e-30), ((6, 6), -5.0)):
        bad = sparse.clone()
        bad[(0, 0, *where)] = value
        mask = bad != 0  # a user mask cannot make a missing value an anchor either
        for m in (None, mask):
            out = PoissonPrior(d_max=20.0)(1 / depth, bad, m)
            assert float(out.min()) >= 0.0 and float(out.max()) <= 20.0
            torch.testing.assert_close(out, ref)


@pytest.mark.parametrize("d_max", [-1.0, 0.0, 5e-4, float("nan"), float("inf"), "x", True])
def test_d_max_is_checked_by_every_function_that_takes_it(d_max):
    from oasis_modules import anchor_mask
    from oasis_modules.synthetic.mde import fitted_absrel

    depth, sparse = _scene()
    message = rf"^d_max must be (None or )?a finite number above 0.001, got {re.escape(repr(d_max))}"
    for call in (
        lambda: poisson_prior(depth, sparse, d_max=d_max),
        lambda: poisson_prior(depth, sparse, d_max=d_max, sync_free=True),
        lambda: anchor_mask(sparse, d_max=d_max),
        lambda: align_scale_shift(1 / depth, sparse, d_max=d_max),
        lambda: PoissonPrior(d_max=d_max),
        lambda: OASISDC(d_max=d_max),
        lambda: fitted_absrel(1 / depth, depth, d_max=d_max),
    ):
        with pytest.raises(ValueError, match=message):
            call()


def test_the_functional_prior_stays_within_d_max():
    depth, sparse = _scene()
    guide = depth * 20.0  # a guide far beyond d_max (up to 200 m)
    for sync_free in (False, True):
        out = poisson_prior(guide, sparse, d_max=80.0, sync_free=sync_free)
        assert float(out.min()) >= 0.0 and float(out.max()) == 80.0
        free = poisson_prior(guide, sparse, sync_free=sync_free)  # without d_max: the solution as it is
        torch.testing.assert_close(out, free.clamp(0.0, 80.0))
        assert float(free.max()) > 80.0
    no_anchor = poisson_prior(guide, torch.zeros_like(sparse), d_max=80.0)  # nothing to solve: the guide, clamped
    torch.testing.assert_close(no_anchor, guide.clamp(0.0, 80.0))


def test_a_map_under_3x3_names_relative():
    image, tiny = torch.rand(1, 3, 2, 2), torch.full((1, 1, 2, 2), 0.5)
    sparse = torch.full((1, 1, 2, 2), 3.0)
    too_small = r"^relative must be at least 3x3 pixels \(H, W >= 3\), got shape \(1, 1, 2, 2\)"
    with pytest.raises(ValueError, match=too_small):
        PoissonPrior()(tiny, sparse)
    for model in (OASISDC(d_max=20.0), OASISDC(d_max=20.0, use_scale=False)):
        with pytest.raises(ValueError, match=too_small):
            model(image, sparse, tiny)
        with pytest.raises(ValueError, match=too_small):
            model.compute_prior(sparse, tiny)


# ---------------------------------------------------------------- 16: small things


def test_batch_size_zero_is_named():
    with pytest.raises(ValueError, match=r"relative has batch size 0 \(shape \(0, 1, 8, 8\)\)"):
        PoissonPrior()(torch.zeros(0, 1, 8, 8), torch.zeros(0, 1, 8, 8))


def test_errors_blame_relative_not_the_internal_guide():
    depth, sparse = _scene()
    bad = (1 / depth).clone()
    bad[0, 0, 2, 2] = float("nan")
    for model in (OASISDC(d_max=20.0), OASISDC(d_max=20.0, use_scale=False)):
        with pytest.raises(ValueError, match="^relative must be finite"):
            model(torch.rand(1, 3, 16, 20), sparse, bad)


def test_a_capped_solve_warns_in_the_forward_pass():
    depth, sparse = _scene(1, 64, 80)
    guide = depth + torch.linspace(0, 3, 80)  # far from the anchors: a real correction to make
    with pytest.warns(RuntimeWarning, match=r"poisson_prior: sample\(s\) \[0\] did not reach tol=1e-06 in max_iter=1"):
        poisson_prior(guide, sparse, max_iter=1)


def test_alignment_of_a_frame_with_one_anchor_names_the_sample():
    depth, sparse = _scene(2)
    sparse[1] = 0
    sparse[1, 0, 2, 2] = 4.0
    with pytest.raises(ValueError, match=r"sample\(s\) \[1\] have \[1\]"):
        align_scale_shift(1 / depth, sparse)


# ---------------------------------------------------------------- 13: the command line


def _cli_files(tmp_path):
    import cv2
    import numpy as np

    cv2.imwrite(str(tmp_path / "i.png"), np.zeros((24, 32, 3), np.uint8))
    s = np.zeros((24, 32), np.uint16)
    s[::3, ::3] = 2000
    cv2.imwrite(str(tmp_path / "s.png"), s)
    np.save(tmp_path / "r.npy", np.random.default_rng(0).random((24, 32)).astype(np.float32))
    (tmp_path / "garbage.ckpt").write_bytes(b"\0" * 100)
    torch.save({"a": torch.zeros(3)}, tmp_path / "weights.pth")
    np.save(tmp_path / "empty.npy", np.zeros(0))
    return ["complete", "--image", str(tmp_path / "i.png"), "--sparse", str(tmp_path / "s.png"),
            "--out", str(tmp_path / "o.png"), "--overwrite"]  # fmt: skip


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--relative", "r.npy", "--checkpoint", "garbage.ckpt"], "could not be read as a PyTorch checkpoint"),
        (["--relative", "r.npy", "--checkpoint", "weights.pth"], "is not an OASIS-DC checkpoint"),
        (["--relative", "empty.npy"], "must hold one (H, W) map"),
        (["--relative", "missing.npy"], "does not exist"),
    ],
)
def test_cli_user_errors_are_one_line(tmp_path, capsys, extra, message):
    from lightning_app.commands.cli import main

    args = _cli_files(tmp_path) + [str(tmp_path / a) if a.endswith((".npy", ".ckpt", ".pth")) else a for a in extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("oasis-dc complete: error: ") and message in err[0]
    with pytest.raises((ValueError, FileNotFoundError)):
        main([*args, "--debug"])  # --debug: the traceback


@pytest.mark.parametrize("value", ["0", "-256", "nan"])
def test_cli_depth_scale_is_validated(tmp_path, capsys, value):
    from lightning_app.commands.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main([*_cli_files(tmp_path), "--relative", str(tmp_path / "r.npy"), "--depth-scale", value])
    assert exit_info.value.code == 2 and "--depth-scale must be a positive number" in capsys.readouterr().err


def test_evaluate_names_a_bad_frame_or_skips_it_for_every_method():
    from lightning_app.evaluation import evaluate_dataset, method_table

    frames = []
    for i in range(3):
        depth, sparse = _scene(1, 24, 32, seed=i)
        if i == 1:
            sparse = torch.zeros_like(sparse)
            sparse[0, 0, 4, 4] = 3.0  # one point: the prior cannot align it
        frames.append({"image": torch.rand(3, 24, 32), "sparse": sparse[0], "gt": depth[0], "relative": 1 / depth[0],
                       "key": f"f{i}"})  # fmt: skip
    methods = method_table(20.0)
    with pytest.raises(ValueError, match=r"frame 'f1', method 'aligned monocular map'"):
        evaluate_dataset(frames, methods)
    skipped: list = []
    out = evaluate_dataset(frames, methods, on_error="skip", skipped=skipped)
    assert [k for k, _ in skipped] == ["f1"] and "at least 2 anchors" in skipped[0][1]
    assert all(row["frames"] == 2 for row in out.values())


def test_dataset_names_a_non_finite_relative_map(tmp_path):
    import cv2
    import numpy as np

    from oasis_modules.data import DepthFolder

    for sub in ("rgb", "sparse", "gt", "relative"):
        (tmp_path / sub).mkdir()
    cv2.imwrite(str(tmp_path / "rgb" / "a.png"), np.zeros((8, 10, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "sparse" / "a.png"), np.full((8, 10), 512, np.uint16))
    cv2.imwrite(str(tmp_path / "gt" / "a.png"), np.full((8, 10), 512, np.uint16))
    rel = np.ones((8, 10), np.float32)
    rel[2, 3] = np.nan
    np.save(tmp_path / "relative" / "a.npy", rel)
    with pytest.raises(ValueError, match=r"the relative map of 'a' \(.*a\.npy'\) holds 1 NaN or infinite"):
        DepthFolder(tmp_path, relative_space="disparity")[0]


def test_typed_options_fail_at_parse_time(capsys):
    from lightning_app.commands.cli import main
    from lightning_app.datamodule import DepthCompletionDataModule

    with pytest.raises(ValueError, match=r"dataset_args has 'hieght'.*did you mean 'height'\?"):
        DepthCompletionDataModule("synthetic", dataset_args={"hieght": 32})
    # the CLI: a bad schedule is refused by the parser, before any Trainer starts
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", "synthetic_street_1shot", "--model.schedule=cosin", "--print_config"])
    assert exit_info.value.code != 0
    err = capsys.readouterr().err
    assert "schedule" in err and "cosin" in err and len(err.strip().splitlines()) == 1
    # a dataset_args key that no dataset takes: refused while parsing (--print_config builds nothing)
    with pytest.raises(SystemExit):
        main(["fit", "--config", "synthetic_street_1shot", '--data.dataset_args={"hieght": 3}', "--print_config"])
    err = capsys.readouterr().err
    assert "dataset_args" in err and "hieght" in err and len(err.strip().splitlines()) == 1
