import pathlib

import cv2
import numpy as np
import pytest
import torch

from oasis_modules.mde import IMAGENET_MEAN, IMAGENET_STD, depth_anything_input_size, depth_anything_preprocess

KITTI_IMAGE = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_dc" / "image"


def _official_size(h, w, n=518, multiple=14):
    """The official Resize(keep_aspect_ratio, resize_method='lower_bound', ensure_multiple_of=14), in numpy."""
    scale = max(n / h, n / w)

    def constrain(x):
        y = int(np.round(x / multiple) * multiple)
        return int(np.ceil(x / multiple) * multiple) if y < n else y

    return constrain(scale * h), constrain(scale * w)


@pytest.mark.parametrize(
    ("size", "expected"),
    [
        ((375, 1242), (518, 1722)),  # KITTI
        ((1242, 375), (1722, 518)),  # portrait
        ((480, 640), (518, 686)),  # NYU, VGA
        ((768, 1024), (518, 686)),  # DIODE: downscaled
        ((518, 518), (518, 518)),
        ((10, 14), (518, 728)),  # tiny: upscaled
        ((518, 539), (518, 532)),  # 539 / 14 = 38.5 rounds half to even, as numpy does
        ((518, 525), (518, 532)),  # 37.5 -> 38
    ],
)
def test_input_size_of_known_aspect_ratios(size, expected):
    assert depth_anything_input_size(*size) == expected


def test_input_size_matches_the_official_rule_for_many_aspect_ratios():
    rng = np.random.default_rng(0)
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 3000, size=2))
        n = int(rng.choice([518, 520, 364, 700]))
        got = depth_anything_input_size(h, w, n)
        assert got == _official_size(h, w, n), (h, w, n)
        assert got[0] % 14 == 0 and got[1] % 14 == 0 and min(got) >= n
        assert abs(got[1] / got[0] - w / h) <= (w / h) * 2 * 14 / min(got)  # the aspect ratio is kept


def test_a_bound_that_is_no_multiple_of_14_rounds_up():
    assert depth_anything_input_size(100, 200, 520) == (532, 1036)


def _cv2_reference(rgb, size):
    out = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)
    return (out - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)


@pytest.mark.parametrize("size", [(37, 53), (700, 300), (518, 518)])
def test_preprocess_is_the_official_bicubic_resize_and_imagenet_normalisation(size):
    rgb = cv2.GaussianBlur(np.random.default_rng(1).random((*size, 3)), (5, 5), 1.5)
    x = torch.from_numpy(rgb).permute(2, 0, 1).unsqueeze(0).float()
    out = depth_anything_preprocess(x)
    expected = _cv2_reference(rgb, depth_anything_input_size(*size))
    assert out.shape == (1, 3, *expected.shape[:2]) and out.dtype == torch.float32
    np.testing.assert_allclose(out[0].permute(1, 2, 0).numpy(), expected, atol=2e-3)


@pytest.mark.skipif(not KITTI_IMAGE.is_dir(), reason="shared/data is absent")
def test_preprocess_of_a_real_kitti_frame_matches_opencv():
    bgr = cv2.imread(str(KITTI_IMAGE / "0000000005.png"))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) / 255.0
    x = torch.from_numpy(rgb).permute(2, 0, 1).unsqueeze(0).float()
    out = depth_anything_preprocess(x)
    assert out.shape == (1, 3, 518, 1722)
    np.testing.assert_allclose(out[0].permute(1, 2, 0).numpy(), _cv2_reference(rgb, (518, 1722)), atol=2e-3)


def test_batches_are_resized_together_and_uint8_is_scaled():
    images = torch.randint(0, 256, (2, 3, 20, 30), dtype=torch.uint8)
    out = depth_anything_preprocess(images, input_size=28)
    torch.testing.assert_close(out, depth_anything_preprocess(images.float() / 255, input_size=28))
    assert out.shape == (2, 3, 28, 42)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="height must be a positive integer, got 0"):
        depth_anything_input_size(0, 10)
    with pytest.raises(ValueError, match="input_size must be an integer >= 14, got 7"):
        depth_anything_input_size(10, 10, 7)
    with pytest.raises(ValueError, match=r"got values in \[-0.5, 0.5\]"):
        depth_anything_preprocess(torch.linspace(-0.5, 0.5, 300).view(1, 3, 10, 10))
    with pytest.raises(
        TypeError, match="images must be uint8 or a floating tensor in \\[0, 1\\], got dtype torch.int32"
    ):
        depth_anything_preprocess(torch.zeros(1, 3, 4, 4, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"images has batch size 0 \(shape \(0, 3, 4, 4\)\): at least one sample"):
        depth_anything_preprocess(torch.zeros(0, 3, 4, 4))
