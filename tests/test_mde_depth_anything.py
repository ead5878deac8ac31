import pytest
import torch
from _mde_helpers import OFFICIAL, meta_model, random_model
from _mde_reference import ref_forward
from torch.nn import functional as nnf

from oasis_modules import align_scale_shift
from oasis_modules.mde import DepthAnythingV2, depth_anything_preprocess


@pytest.fixture(scope="module")
def vits():
    return random_model("vits", seed=5)


@pytest.mark.parametrize(
    ("encoder", "published"), [("vits", 24.8e6), ("vitb", 97.5e6), ("vitl", 335.3e6), ("vitg", 1.3e9)]
)
def test_parameter_counts_match_the_published_model_sizes(encoder, published):
    n = sum(p.numel() for p in meta_model(encoder).parameters())
    digits = 0.05e6 if published < 1e9 else 0.05e9  # the README rounds to 0.1M (0.1B for the giant)
    assert abs(n - published) <= digits


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl"])
def test_random_models_of_each_encoder_give_finite_maps_of_the_input_size(encoder):
    model = random_model(encoder, seed=2)
    x = torch.randn(2, 3, 56, 70, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(x)
    assert out.shape == (2, 1, 56, 70) and out.dtype == torch.float32
    assert torch.isfinite(out).all() and out.min() >= 0 and out.max() > 0  # ReLU: a disparity is never negative
    assert model.output_space == "disparity"


@pytest.mark.parametrize(("kind", "max_depth"), [("relative", None), ("metric", 20.0)])
def test_forward_matches_the_reference(kind, max_depth):
    model = random_model("vits", kind=kind, max_depth=max_depth, seed=7)
    x = torch.randn(2, 3, 42, 70, generator=torch.Generator().manual_seed(1))
    layers, heads = OFFICIAL["vits"][5], OFFICIAL["vits"][2]
    with torch.no_grad():
        torch.testing.assert_close(
            model(x), ref_forward(model.state_dict(), x, layers, heads, max_depth), rtol=1e-4, atol=1e-4
        )


def test_metric_models_return_metres_below_max_depth():
    model = random_model("vits", kind="metric", max_depth=80.0, seed=3)
    with torch.no_grad():
        pred = model.infer(torch.rand(1, 3, 30, 50), input_size=42)
    assert pred.space == "depth" and model.output_space == "depth"
    assert pred.value.min() > 0 and pred.value.max() < 80.0


def test_batch_equals_per_image(vits):
    images = torch.rand(3, 3, 33, 47, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        batch = vits.infer(images, input_size=42).value
        single = torch.cat([vits.infer(images[i : i + 1], input_size=42).value for i in range(3)])
    torch.testing.assert_close(batch, single, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(batch[0], batch[1])  # the images differ, so must their maps


def test_infer_is_preprocess_forward_and_bilinear_resize_back(vits):
    images = torch.rand(2, 3, 40, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        pred = vits.infer(images, input_size=56)
        x = depth_anything_preprocess(images, input_size=56)
        expected = nnf.interpolate(vits(x), size=(40, 64), mode="bilinear", align_corners=True)
    assert x.shape == (2, 3, 56, 84)
    assert pred.value.shape == (2, 1, 40, 64) and pred.space == "disparity"
    torch.testing.assert_close(pred.value, expected)


def test_infer_accepts_uint8_and_keeps_float64(vits):
    images = torch.randint(0, 256, (1, 3, 20, 30), dtype=torch.uint8, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        from_uint8 = vits.infer(images, input_size=28)
        from_float = vits.infer(images.float() / 255, input_size=28)
        from_double = vits.infer(images.double() / 255, input_size=28)
    torch.testing.assert_close(from_uint8.value, from_float.value)
    assert from_uint8.value.dtype == torch.float32 and from_double.value.dtype == torch.float64


def test_output_space_feeds_align_scale_shift(vits):
    images = torch.rand(1, 3, 28, 42, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        pred = vits.infer(images, input_size=28)
    sparse = torch.zeros_like(pred.value)
    sparse[..., ::3, ::3] = 5.0 + 10 * torch.rand(1, 1, 10, 14, generator=torch.Generator().manual_seed(6))
    metric, _, _ = align_scale_shift(pred.value, sparse, space=pred.space, d_max=80.0)
    assert metric.shape == (1, 1, 28, 42) and torch.isfinite(metric).all()


def test_bfloat16_runs_on_cpu_and_stays_close_to_float32():
    model32 = random_model("vits", seed=2)
    model16 = random_model("vits", seed=2, dtype=torch.bfloat16)
    images = torch.rand(2, 3, 30, 40, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        ref = model32.infer(images, input_size=42).value
        pred = model16.infer(images, input_size=42)
        raw = model16(torch.randn(1, 3, 28, 28))
    assert raw.dtype == torch.bfloat16 and torch.isfinite(raw).all()
    assert pred.value.dtype == torch.float32 and torch.isfinite(pred.value).all()
    err = (pred.value - ref).abs()
    assert err.mean() <= 0.02 * ref.abs().mean() and err.max() <= 0.05 * ref.abs().max()


def test_new_models_are_trainable_and_differentiable():
    model = random_model("vits", seed=9).train()
    assert all(p.requires_grad for p in model.parameters())
    images = torch.rand(1, 3, 28, 28, requires_grad=True)
    model.infer(images, input_size=28).value.sum().backward()
    assert images.grad is not None and model.depth_head.scratch.output_conv1.weight.grad is not None


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match=r"encoder must be one of \('vits', 'vitb', 'vitl', 'vitg'\), got 'vith'"):
        DepthAnythingV2("vith")
    with pytest.raises(ValueError, match="kind must be one of .*got 'absolute'"):
        DepthAnythingV2("vits", kind="absolute")
    with pytest.raises(ValueError, match="kind='metric' needs max_depth in metres: 20 .* 80"):
        meta_model("vits", kind="metric")
    with pytest.raises(ValueError, match="max_depth applies to kind='metric' only"):
        meta_model("vits", max_depth=20.0)
    with pytest.raises(ValueError, match="max_depth must be a positive number, got -1"):
        meta_model("vits", kind="metric", max_depth=-1.0)
    with pytest.raises(ValueError, match="input_size must be an integer >= 14, got 10"):
        DepthAnythingV2("vits", input_size=10)


def test_bad_inputs_are_refused(vits):
    with pytest.raises(ValueError, match=r"positive multiples of 14, got 30 x 42; use infer\(\)"):
        vits(torch.zeros(1, 3, 30, 42))
    with pytest.raises(ValueError, match=r"x must have shape \(B, 3, H, W\) with B >= 1, got \(1, 1, 28, 28\)"):
        vits(torch.zeros(1, 1, 28, 28))
    with pytest.raises(TypeError, match="x must be a floating torch.Tensor.*got dtype torch.int64"):
        vits(torch.zeros(1, 3, 28, 28, dtype=torch.long))
    with pytest.raises(ValueError, match="x must be on the model's device cpu, got meta"):
        vits(torch.zeros(1, 3, 28, 28, device="meta"))
    with pytest.raises(ValueError, match=r"RGB in \[0, 1\], got values in \[0, 255\].*divide by 255"):
        vits.infer(torch.linspace(0, 255, 1200).view(1, 3, 20, 20))
    with pytest.raises(ValueError, match=r"images must have shape \(B, 3, H, W\) \(RGB\), got \(3, 20, 20\)"):
        vits.infer(torch.rand(3, 20, 20))
    with pytest.raises(ValueError, match="images must be finite everywhere"):
        vits.infer(torch.full((1, 3, 20, 20), float("nan")))


def test_repr_names_the_configuration(vits):
    assert repr(vits) == "DepthAnythingV2(encoder='vits', kind='relative', max_depth=None, input_size=518)"
    assert "max_depth=20.0" in repr(meta_model("vitl", kind="metric", max_depth=20))


def test_a_kornia_without_dinov2_breaks_only_the_model_build():
    """A kornia release that moves its DINOv2 leaves ``import oasis_modules`` working; building the model names it."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['kornia.feature.dedode.transformer.dinov2'] = None\n"
        "import oasis_modules, oasis_modules.mde\n"
        "from oasis_modules import poisson_prior\n"
        "try:\n"
        "    oasis_modules.mde.DepthAnythingV2('vits')\n"
        "except ImportError as err:\n"
        "    print('IMPORT-ERROR', err)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "IMPORT-ERROR" in out.stdout
    assert "kornia.feature.dedode.transformer.dinov2.vit_small" in out.stdout
    assert "could not be imported from this kornia" in out.stdout and "None in sys.modules" in out.stdout
    assert "'kornia>=0.8,<0.10'" in out.stdout and "tested with 0.9.2" in out.stdout


@pytest.mark.parametrize(
    ("version", "expected"),
    [("0.9.2", "is within the range pyproject.toml pins"), ("0.10.1", "pip install 'kornia>=0.8,<0.10'")],
)
def test_the_kornia_message_is_right_inside_and_outside_the_pinned_range(monkeypatch, version, expected):
    import sys

    import kornia

    from oasis_modules.mde import MissingDependencyError
    from oasis_modules.mde.depth_anything import _dinov2_builder

    monkeypatch.setitem(sys.modules, "kornia.feature.dedode.transformer.dinov2", None)
    monkeypatch.setattr(kornia, "__version__", version)
    with pytest.raises(MissingDependencyError) as info:
        _dinov2_builder("vits")
    message = str(info.value)
    assert f"this kornia ({version})" in message and expected in message and "does not have" not in message
    assert "ModuleNotFoundError: import of kornia.feature.dedode.transformer.dinov2 halted" in message


def test_the_kornia_range_of_the_messages_is_the_pyproject_pin():
    """The range the messages name and check is the one pyproject.toml pins (one would drift from the other)."""
    from pathlib import Path

    from oasis_modules.mde.depth_anything import _KORNIA_RANGE, _in_pinned_range

    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()  # no tomllib on Python 3.10
    pins = [line.split('"')[1] for line in text.splitlines() if line.strip().startswith('"kornia')]
    assert pins == [f"kornia{_KORNIA_RANGE}"]
    assert [_in_pinned_range(v) for v in ("0.8.0", "0.9.2", "0.10.0", "0.10.0rc1", "0.7.9", "nightly")] == [
        True, True, False, False, False, False,
    ]  # fmt: skip
