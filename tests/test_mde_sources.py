import json

import numpy as np
import pytest
import torch
from _mde_helpers import random_model

from oasis_modules.mde import (
    MANIFEST_NAME,
    CallableSource,
    ModelSource,
    PrecomputedSource,
    RelativeDepthSource,
    as_relative_source,
    map_key,
    write_map,
)

IMAGES = torch.rand(2, 3, 6, 8, generator=torch.Generator().manual_seed(0))
MAPS = np.random.default_rng(1).random((2, 6, 8)).astype(np.float32) * 10


@pytest.fixture(scope="module")
def vits():
    return random_model("vits", seed=12)


@pytest.mark.parametrize(("suffix", "png_scale", "atol"), [(".npy", None, 0), (".pfm", None, 0), (".png", 1000, 1e-3)])
def test_precomputed_maps_are_found_by_image_name(tmp_path, suffix, png_scale, atol):
    (tmp_path / "seq").mkdir()
    write_map(tmp_path / f"a{suffix}", MAPS[0], png_scale=png_scale)
    write_map(tmp_path / "seq" / f"b{suffix}", MAPS[1], png_scale=png_scale)
    source = PrecomputedSource(tmp_path, suffix=suffix, png_scale=png_scale)
    pred = source(IMAGES, names=["a.png", "seq/b.jpg"])
    assert pred.space == "disparity" and pred.value.shape == (2, 1, 6, 8) and pred.value.dtype == torch.float32
    torch.testing.assert_close(pred.value[:, 0], torch.from_numpy(MAPS), rtol=0, atol=atol)


def test_maps_are_cached_by_name_and_the_cache_is_bounded(tmp_path):
    for i, name in enumerate("abc"):
        write_map(tmp_path / f"{name}.npy", MAPS[i % 2])
    source = PrecomputedSource(tmp_path, cache_size=2)
    first = source(IMAGES[:1], names=["a.png"]).value
    (tmp_path / "a.npy").unlink()
    torch.testing.assert_close(source(IMAGES[:1], names=["a.png"]).value, first)  # served from memory
    source(IMAGES[:1], names=["b.png"])
    source(IMAGES[:1], names=["c.png"])  # evicts "a", the least recently used
    with pytest.raises(FileNotFoundError, match=r"no precomputed map for image 'a.png': .*a\.npy' does not exist"):
        source(IMAGES[:1], names=["a.png"])


def test_the_manifest_gives_the_defaults(tmp_path):
    write_map(tmp_path / "a.png", MAPS[0], png_scale=256)
    (tmp_path / MANIFEST_NAME).write_text(json.dumps({"suffix": ".png", "png_scale": 256, "space": "depth"}))
    source = PrecomputedSource(tmp_path)
    assert (source.suffix, source.png_scale, source.space) == (".png", 256, "depth")
    assert source(IMAGES[:1], names=["a.png"]).space == "depth"


def test_precomputed_source_refuses_what_it_cannot_serve(tmp_path):
    write_map(tmp_path / "a.npy", np.zeros((5, 8)))
    source = PrecomputedSource(tmp_path)
    with pytest.raises(ValueError, match=r"the map of 'a.png' .* is 5 x 8, its image is 6 x 8: .*another size"):
        source(IMAGES[:1], names=["a.png"])
    with pytest.raises(ValueError, match=r"needs one name per image \(2\), got None"):
        source(IMAGES)
    with pytest.raises(ValueError, match="must be relative to its folder and stay inside it, got '../x.png'"):
        source(IMAGES[:1], names=["../x.png"])
    with pytest.raises(FileNotFoundError, match="map folder .* does not exist"):
        PrecomputedSource(tmp_path / "nope")
    with pytest.raises(ValueError, match="suffix='.png' needs png_scale"):
        PrecomputedSource(tmp_path, suffix=".png")
    with pytest.raises(ValueError, match=r"space must be one of \('disparity', 'depth'\), got 'inverse'"):
        PrecomputedSource(tmp_path, space="inverse")


def test_callable_source_checks_the_output():
    source = CallableSource(lambda x: x.mean(1, keepdim=True), space="depth")
    pred = source(IMAGES)
    assert pred.space == "depth"
    torch.testing.assert_close(pred.value, IMAGES.mean(1, keepdim=True))
    with pytest.raises(ValueError, match=r"must return shape \(2, 1, 6, 8\) for images \(2, 3, 6, 8\), got \(2, 3, "):
        CallableSource(lambda x: x)(IMAGES)
    with pytest.raises(TypeError, match="must return a floating tensor .*got ndarray"):
        CallableSource(lambda x: x.numpy())(IMAGES)
    with pytest.raises(TypeError, match="fn must be callable, got int"):
        CallableSource(3)


def test_model_source_is_the_model_without_gradients(vits):
    source = ModelSource(vits, input_size=28)
    pred = source(IMAGES, names=["ignored"] * 2)
    with torch.no_grad():
        expected = vits.infer(IMAGES, input_size=28)
    assert pred.space == expected.space == "disparity" and not pred.value.requires_grad
    torch.testing.assert_close(pred.value, expected.value)


def test_as_relative_source_dispatches_and_checks_the_space(vits, tmp_path):
    assert isinstance(as_relative_source(vits), ModelSource)
    assert isinstance(as_relative_source(str(tmp_path)), PrecomputedSource)
    assert isinstance(as_relative_source(tmp_path, space="depth"), PrecomputedSource)
    fn = as_relative_source(lambda x: x[:, :1], space="depth")
    assert isinstance(fn, CallableSource) and fn.space == "depth"
    own = CallableSource(lambda x: x[:, :1])
    assert as_relative_source(own) is own
    for source in (as_relative_source(vits), own, PrecomputedSource(tmp_path)):
        assert isinstance(source, RelativeDepthSource)
    with pytest.raises(ValueError, match="space='depth' contradicts the source, whose output is 'disparity'"):
        as_relative_source(vits, space="depth")
    with pytest.raises(TypeError, match="must be a DepthAnythingV2, a folder of maps, .*got int"):
        as_relative_source(3)


def test_map_key_drops_the_extension_only():
    assert map_key("drive/0000000005.png") == "drive/0000000005"
    assert map_key("a.b.jpg") == "a.b"
