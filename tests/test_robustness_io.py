"""Bad files for the readers and writers: a named error within a second, never a hang or a wrong answer.

Every reader that parses a header runs under :func:`_raises_within`, so a regression to an unbounded loop fails the
test instead of hanging the suite.
"""

from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_mde_commands import images, weights  # noqa: F401 - the fixtures: a random-weight checkpoint, 3 images

import lightning_app.commands.precompute_mde as commands
from lightning_app.commands.cli import main
from lightning_app.writer import write_png_atomic
from oasis_modules.data import NYUv2DepthCompletion, read_nyu_splits
from oasis_modules.data._io import calib_entry, read_calib, read_depth_npy, read_numbers, read_rgb
from oasis_modules.data.formats import read_diode_depth, read_kitti_object_calib, read_nyu_raw_depth, read_sun_depth
from oasis_modules.mde import read_map, write_map
from oasis_modules.mde.maps_io import STALE_TEMP_AGE_S, atomic_write

FAST = ["--input-size", "28", "--no-progress"]


def _raises_within(fn, *args, seconds: float = 5.0) -> BaseException:
    """Run ``fn(*args)`` in a daemon thread; fail if it is still running after ``seconds``, or if it returns."""
    result: dict[str, object] = {}

    def target():
        try:
            result["value"] = fn(*args)
        except BaseException as err:  # noqa: BLE001 - handed to the test
            result["error"] = err

    thread = threading.Thread(target=target, daemon=True)
    start = time.monotonic()
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"{fn.__name__} still running after {seconds} s: a hang"
    assert "error" in result, f"{fn.__name__} returned {result.get('value')!r} instead of raising"
    assert time.monotonic() - start < seconds
    return result["error"]


def _assert_named_error(err: BaseException, kind: type, path: Path, *patterns: str) -> None:
    assert isinstance(err, kind), f"expected {kind.__name__}, got {type(err).__name__}: {err}"
    message = str(err)
    assert str(path) in message, f"the message does not name {path}: {message}"
    for pattern in patterns:
        assert re.search(pattern, message), f"{pattern!r} not in {message!r}"


# --- one image reader: 8- and 16-bit accepted, float and other depths refused ------------------------------------


def test_a_float32_tiff_is_refused_by_the_one_image_reader(tmp_path):
    path = tmp_path / "f.tiff"
    assert cv2.imwrite(str(path), np.random.default_rng(0).random((8, 9, 3)).astype(np.float32))
    for reader in (read_rgb, commands.read_rgb):
        with pytest.raises(ValueError) as info:
            reader(path)
        _assert_named_error(info.value, ValueError, path, "dtype float32", r"8-bit \(uint8\)", r"16-bit \(uint16\)")
    signed = tmp_path / "s.tiff"
    assert cv2.imwrite(str(signed), np.zeros((4, 5, 3), np.int16))
    with pytest.raises(ValueError, match=r"s.tiff' has dtype int16; accepted"):
        commands.read_rgb(signed)


def test_8_and_16_bit_images_keep_their_scaling(tmp_path):
    rng = np.random.default_rng(1)
    bgr16 = rng.integers(0, 65536, (6, 7, 3), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), bgr16)
    rgb16 = bgr16[:, :, ::-1]
    x = commands.read_rgb(tmp_path / "d.png")
    assert x.shape == (1, 3, 6, 7) and x.dtype == torch.float32
    np.testing.assert_allclose(x[0].permute(1, 2, 0).numpy(), rgb16 / 65535.0, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(read_rgb(tmp_path / "d.png"), np.round(rgb16 / 257.0).astype(np.uint8))
    grey8 = rng.integers(0, 256, (6, 7), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), grey8)
    y = commands.read_rgb(tmp_path / "g.png")[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(y, np.repeat(grey8[:, :, None], 3, 2) / np.float32(255), rtol=0, atol=1e-7)


def test_precompute_mde_refuses_a_float_tiff_and_writes_the_rest(weights, images, tmp_path, capsys):  # noqa: F811
    cv2.imwrite(str(images / "f.tiff"), np.full((20, 30, 3), 0.5, np.float32))
    out = tmp_path / "maps"
    assert main(["precompute-mde", "--weights", str(weights), "--images", str(images), "--out", str(out), *FAST]) == 1
    captured = capsys.readouterr()
    assert "3 map(s) written, 0 already there, 1 failed" in captured.out
    assert re.search(r"failed: f.tiff: .*f.tiff' has dtype float32; accepted", captured.err)
    assert sorted(p.name for p in out.glob("*.npy")) == ["a.npy", "b.npy", "c.npy"]  # no f.npy of garbage


# --- one bad image does not stop precompute-mde ---------------------------------------------------------------------


def test_precompute_mde_reports_an_empty_image_and_writes_the_rest(weights, images, tmp_path, capsys):  # noqa: F811
    (images / "0_empty.png").write_bytes(b"")
    (images / "z_empty.jpg").write_bytes(b"")
    out = tmp_path / "maps"
    args = ["--weights", str(weights), "--images", str(images), "--out", str(out), "--batch-size", "2"]
    assert main(["precompute-mde", *args, *FAST]) == 1
    captured = capsys.readouterr()
    assert "3 map(s) written, 0 already there, 2 failed" in captured.out
    failed = [line for line in captured.err.splitlines() if "failed:" in line]
    assert len(failed) == 2, captured.err  # one line per bad file
    assert failed[0].startswith("  failed: 0_empty.png: ") and "is empty (0 bytes)" in failed[0]
    assert failed[1].startswith("  failed: z_empty.jpg: ") and str(images / "z_empty.jpg") in failed[1]
    assert sorted(p.name for p in out.glob("*.npy")) == ["a.npy", "b.npy", "c.npy"]
    # a rerun retries only the bad files, and still says which
    assert main(["precompute-mde", *args, *FAST]) == 1
    assert "0 map(s) written, 3 already there, 2 failed" in capsys.readouterr().out


def test_an_empty_image_is_a_named_error(tmp_path):
    (tmp_path / "e.png").write_bytes(b"")
    for reader in (read_rgb, commands.read_rgb):
        _assert_named_error(_raises_within(reader, tmp_path / "e.png"), ValueError, tmp_path / "e.png", "empty")


# --- PFM scale and KITTI calibrations --------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [b"0", b"-0.0", b"nan", b"inf", b"-inf", b"abc"])
def test_a_pfm_with_a_zero_or_non_finite_scale_is_refused(tmp_path, scale):
    path = tmp_path / "s.pfm"
    path.write_bytes(b"Pf\n3 2\n" + scale + b"\n" + np.arange(6, dtype="<f4").tobytes())
    err = _raises_within(read_map, path)
    _assert_named_error(err, ValueError, path, "scale", re.escape(scale.decode()))


def test_a_pfm_of_zero_size_is_refused(tmp_path):
    path = tmp_path / "z.pfm"
    path.write_bytes(b"Pf\n0 2\n-1.0\n")
    _assert_named_error(_raises_within(read_map, path), ValueError, path, r"0 x 2")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_kitti_calibration_is_refused(tmp_path, value):
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text(
        "calib_time: 09-Jan-2012 13:57:47\nR_rect_00: 1 0 0 0 1 0 0 0 1\n"
        f"P_rect_02: 721.5 0 609.6 0 0 721.5 {value} 0 0 0 1 0\n"
    )
    calib = read_calib(path)
    assert calib_entry(calib, "R_rect_00", 9, path).size == 9  # the finite entries still read
    with pytest.raises(ValueError) as info:
        calib_entry(calib, "P_rect_02", 12, path)
    _assert_named_error(info.value, ValueError, path, "'P_rect_02'", "non-finite")


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_a_non_finite_kitti_object_calibration_is_refused(tmp_path, value):
    path = tmp_path / "000000.txt"
    lines = [f"P{i}: 700 0 600 0 0 700 180 0 0 0 1 0" for i in range(4)]
    lines += ["R0_rect: 1 0 0 0 1 0 0 0 1", f"Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 {value}", ""]
    path.write_text("\n".join(lines))
    err = _raises_within(read_kitti_object_calib, path)
    _assert_named_error(err, ValueError, path, "'Tr_velo_to_cam'", "non-finite")
    path.write_text("\n".join(lines).replace(value, "0.27") + "P2_note: not numbers\n")
    assert read_kitti_object_calib(path)["Tr_velo_to_cam"].shape == (3, 4)  # an unused text entry is skipped
    good = "\n".join(lines).replace(value, "0.27")
    path.write_text(good.replace("R0_rect: 1 0 0", "R0_rect: 1 0"))  # 8 numbers
    _assert_named_error(_raises_within(read_kitti_object_calib, path), ValueError, path, "'R0_rect'", "9 numbers")
    path.write_text("\n".join(lines).replace(value, "zero"))
    _assert_named_error(_raises_within(read_kitti_object_calib, path), ValueError, path, "'Tr_velo_to_cam'", "zero")


# --- bounded header parsers: empty, header cut, payload short -------------------------------------------------------


def _pgm(w: int = 4, h: int = 3) -> bytes:
    return f"P5\n# a comment\n{w} {h}\n65535\n".encode() + np.full(w * h, 500, "<u2").tobytes()


def _pfm() -> bytes:
    return b"Pf\n4 3\n-1.0\n" + np.arange(12, dtype="<f4").tobytes()


def _npy() -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ones((5, 6), np.float32))
    return buf.getvalue()


_TRUNCATED = {
    "pgm empty": ("d.pgm", read_nyu_raw_depth, b"", "empty"),
    "pgm magic only": ("d.pgm", read_nyu_raw_depth, b"P5", "header"),
    "pgm magic and newline": ("d.pgm", read_nyu_raw_depth, b"P5\n", "header"),
    "pgm cut in the size": ("d.pgm", read_nyu_raw_depth, b"P5\n# c\n4 ", "header"),
    "pgm comment to the end": ("d.pgm", read_nyu_raw_depth, b"P5\n# a comment with no newline", "header"),
    "pgm no maxval newline": ("d.pgm", read_nyu_raw_depth, b"P5\n4 3\n65535", "truncated"),
    "pgm payload short": ("d.pgm", read_nyu_raw_depth, _pgm()[:-5], r"truncated.*19 bytes.*4 x 3.*24"),
    "pgm no payload": ("d.pgm", read_nyu_raw_depth, b"P5\n4 3\n65535\n", "truncated"),
    "pgm size not a number": ("d.pgm", read_nyu_raw_depth, b"P5\nfour 3\n65535\n" + b"\0" * 24, "'four'"),
    "pgm zero size": ("d.pgm", read_nyu_raw_depth, b"P5\n0 3\n65535\n", r"0 x 3"),
    "pgm all whitespace": ("d.pgm", read_nyu_raw_depth, b" \n\t" * 1000, "header"),
    "pfm empty": ("m.pfm", read_map, b"", "empty"),
    "pfm magic only": ("m.pfm", read_map, b"Pf", "header"),
    "pfm cut in the size": ("m.pfm", read_map, b"Pf\n4 ", "header"),
    "pfm cut in the scale": ("m.pfm", read_map, b"Pf\n4 3\n-1.", "header"),
    "pfm payload short": ("m.pfm", read_map, _pfm()[:-3], "truncated: 45 bytes of data for a 4 x 3 map"),
    "npy empty (map)": ("m.npy", read_map, b"", "empty"),
    "npy header cut (map)": ("m.npy", read_map, _npy()[:40], "truncated or corrupt"),
    "npy payload short (map)": ("m.npy", read_map, _npy()[:-7], "truncated or corrupt"),
    "npy empty (depth)": ("d.npy", read_depth_npy, b"", "empty"),
    "npy header cut (depth)": ("d.npy", read_depth_npy, _npy()[:40], "truncated or corrupt"),
    "npy payload short (depth)": ("d.npy", read_depth_npy, _npy()[:-7], "truncated or corrupt"),
}


@pytest.mark.parametrize("case", sorted(_TRUNCATED))
def test_a_truncated_file_is_a_named_error_within_a_second(tmp_path, case):
    name, reader, data, pattern = _TRUNCATED[case]
    path = tmp_path / name
    path.write_bytes(data)
    _assert_named_error(_raises_within(reader, path), ValueError, path, pattern)


def test_whole_files_still_read(tmp_path):
    (tmp_path / "d.pgm").write_bytes(_pgm())
    np.testing.assert_allclose(read_nyu_raw_depth(tmp_path / "d.pgm"), np.full((3, 4), 351.3 / 592.5), rtol=1e-6)
    (tmp_path / "m.pfm").write_bytes(_pfm())
    assert read_map(tmp_path / "m.pfm").tolist()[0] == [8.0, 9.0, 10.0, 11.0]
    (tmp_path / "m.npy").write_bytes(_npy())
    assert read_map(tmp_path / "m.npy").shape == (5, 6) and read_depth_npy(tmp_path / "m.npy").shape == (5, 6)


# --- stale temporaries of our own are cleaned -----------------------------------------------------------------------


def _age(path: Path, seconds: float) -> Path:
    t = time.time() - seconds
    os.utime(path, (t, t))
    return path


@pytest.mark.parametrize("writer", ["write_map", "write_png_atomic", "atomic_write"])
def test_stale_temporaries_of_our_own_are_removed_when_a_write_starts(tmp_path, writer):
    def make(name: str, age: float) -> Path:
        path = tmp_path / name
        path.write_bytes(b"half a file")
        return _age(path, age)

    stale = [make(n, 2 * STALE_TEMP_AGE_S) for n in (".a.npy.k3j_9x2q.tmp", ".b.png.0000aaaa.tmp")]
    fresh = make(".c.npy.abcd1234.tmp", 60.0)  # a concurrent writer's live file: kept
    foreign = [".notes.tmp", "x.npy.abcd1234.tmp", ".a.npy.abcd1234.tmp.bak", ".a.npy.ABCD1234.tmp", "keep.npy"]
    foreign = [make(n, 2 * STALE_TEMP_AGE_S) for n in foreign]  # not our naming: kept, however old
    (tmp_path / ".d.npy.abcd1234.tmp").mkdir()  # a folder is never removed
    _age(tmp_path / ".d.npy.abcd1234.tmp", 2 * STALE_TEMP_AGE_S)
    if writer == "write_map":
        write_map(tmp_path / "new.npy", np.ones((2, 2)))
    elif writer == "write_png_atomic":
        write_png_atomic(tmp_path / "new.png", np.zeros((2, 2), np.uint8))
    else:
        atomic_write(tmp_path / "new.bin", lambda f: f.write(b"x"))
    names = sorted(p.name for p in tmp_path.iterdir())
    assert not any(p.exists() for p in stale), names
    assert fresh.is_file() and all(p.is_file() for p in foreign), names
    assert (tmp_path / ".d.npy.abcd1234.tmp").is_dir()


# --- library errors name the file ------------------------------------------------------------------------------------


def test_an_empty_or_corrupt_npz_names_the_file(tmp_path):
    np.savez(tmp_path / "good.npz", depth=np.ones((4, 4)), mask=np.ones((4, 4)))
    data = (tmp_path / "good.npz").read_bytes()
    for name, content in (("empty.npz", b""), ("half.npz", data[: len(data) // 2]), ("junk.npz", b"PK\x03\x04" * 9)):
        (tmp_path / name).write_bytes(content)
        _assert_named_error(_raises_within(read_diode_depth, tmp_path / name), ValueError, tmp_path / name, "npz")
    corrupt = bytearray(data)
    at = data.index(b"depth.npy") + 200  # inside the stored depth array
    corrupt[at : at + 16] = b"\xff" * 16
    (tmp_path / "crc.npz").write_bytes(bytes(corrupt))
    _assert_named_error(_raises_within(read_diode_depth, tmp_path / "crc.npz"), ValueError, tmp_path / "crc.npz")
    assert read_diode_depth(tmp_path / "good.npz").shape == (4, 4)


def test_an_empty_png_map_and_a_binary_text_file_name_the_file(tmp_path):
    (tmp_path / "m.png").write_bytes(b"")
    err = _raises_within(lambda path: read_map(path, png_scale=256.0), tmp_path / "m.png")
    _assert_named_error(err, ValueError, tmp_path / "m.png", "empty")
    (tmp_path / "K.txt").write_bytes(b"\xff\xfe\x00binary")
    _assert_named_error(_raises_within(read_numbers, tmp_path / "K.txt"), ValueError, tmp_path / "K.txt", "text")
    (tmp_path / "calib.txt").write_bytes(b"P_rect_02: \xff\xfe")
    _assert_named_error(_raises_within(read_calib, tmp_path / "calib.txt"), ValueError, tmp_path / "calib.txt")
    (tmp_path / "obj.txt").write_bytes(b"P2: \xff\xfe")
    _assert_named_error(_raises_within(read_kitti_object_calib, tmp_path / "obj.txt"), ValueError, tmp_path / "obj.txt")
    (tmp_path / "sun.png").write_bytes(b"")
    _assert_named_error(_raises_within(read_sun_depth, tmp_path / "sun.png"), ValueError, tmp_path / "sun.png")


def test_a_corrupt_h5_frame_and_splits_file_name_the_file(tmp_path):
    h5py = pytest.importorskip("h5py")
    scipy_io = pytest.importorskip("scipy.io")
    folder = tmp_path / "val" / "official"
    folder.mkdir(parents=True)
    with h5py.File(folder / "00001.h5", "w") as f:
        f["rgb"], f["depth"] = np.zeros((3, 480, 640), np.uint8), np.ones((480, 640), np.float32)
    data = (folder / "00001.h5").read_bytes()
    for content in (b"", b"garbage" * 50, data[: len(data) // 2]):
        (folder / "00001.h5").write_bytes(content)
        err = _raises_within(NYUv2DepthCompletion(tmp_path, "val").__getitem__, 0)
        _assert_named_error(err, ValueError, folder / "00001.h5", "HDF5")
    path = tmp_path / "splits.mat"
    scipy_io.savemat(path, {"trainNdxs": np.array([[1], [3]]), "testNdxs": np.array([[2]])})
    data = path.read_bytes()
    for content in (b"", b"x" * 300, data[: len(data) // 2]):
        path.write_bytes(content)
        _assert_named_error(_raises_within(read_nyu_splits, path, 3), ValueError, path, "MATLAB")
    with h5py.File(path, "w") as f:  # a v7.3 (HDF5) splits file, then cut in half
        f["trainNdxs"], f["testNdxs"] = np.array([[1.0, 3.0]]), np.array([[2.0]])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _assert_named_error(_raises_within(read_nyu_splits, path, 3), ValueError, path, "HDF5")


def test_a_pgm_with_more_bytes_than_its_header_says_is_refused(tmp_path):
    path = tmp_path / "d.pgm"
    path.write_bytes(_pgm() + b"\0\0extra")  # 24 bytes of pixels, then 7 more
    err = _raises_within(read_nyu_raw_depth, path)
    _assert_named_error(err, ValueError, path, r"holds 31 bytes of pixel data, 7 more than its header's 4 x 3", "24")
    path.write_bytes(_pgm())
    assert read_nyu_raw_depth(path).shape == (3, 4)


@pytest.mark.parametrize(
    ("train", "pattern"),
    [
        ([[1.5], [2]], r"trainNdxs .* must hold whole numbers .* 1 of its 2 values are not: \[1\.5\]"),
        ([[1.0], [np.nan]], r"trainNdxs .* must hold whole numbers .* 1 of its 2 values are not: \[nan\]"),
        ([[0], [2]], r"trainNdxs .* must be MATLAB 1-based indices in 1\.\.3, but 1 of its 2 values are not: \[0\]"),
        ([[1], [7]], r"trainNdxs .* must be MATLAB 1-based indices in 1\.\.3, but 1 of its 2 values are not: \[7\]"),
        ([[-1.0], [2.0]], r"1-based indices in 1\.\.3, but 1 of its 2 values are not: \[-1\]"),
    ],
)
def test_a_splits_file_with_indices_that_are_not_frames_is_refused(tmp_path, train, pattern):
    scipy_io = pytest.importorskip("scipy.io")
    path = tmp_path / "splits.mat"
    scipy_io.savemat(path, {"trainNdxs": np.array(train), "testNdxs": np.array([[3]])})
    _assert_named_error(_raises_within(read_nyu_splits, path, 3), ValueError, path, pattern)
    scipy_io.savemat(path, {"trainNdxs": np.array([[1.0], [2.0]]), "testNdxs": np.array([[3]])})  # whole floats: fine
    assert read_nyu_splits(path, 3)["train"].tolist() == [0, 1]


def test_project_lidar_refuses_a_bad_calibration_naming_the_argument():
    from oasis_modules.data.formats import project_lidar

    pts = np.array([[10.0, 0.0, 0.0], [5.0, 0.5, 0.2]])
    to_cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    P = np.array([[100.0, 0, 16, 0], [0, 100.0, 8, 0], [0, 0, 1, 0]])
    assert int((project_lidar(pts, P, (16, 32), to_cam) > 0).sum()) == 2
    nan_p = P.copy()
    nan_p[0, 0] = np.nan
    cases = [
        ((pts, nan_p, (16, 32), to_cam), r"^projection must be finite, but it holds 1 NaN or infinite value\(s\)"),
        ((pts, P[:2], (16, 32), to_cam), r"^projection must have shape \(3, 4\), got \(2, 4\)"),
        ((pts, P, (16, 32), to_cam[:2]), r"^to_camera must have shape \(4, 4\) or \(3, 4\), got \(2, 4\)"),
        ((pts, P, (16, 32), np.where(to_cam == 1, np.inf, to_cam)), r"^to_camera must be finite"),
        ((pts[:, :2], P, (16, 32), to_cam), r"^points must have shape \(N, 3\) or \(N, 3\+\)"),
        ((pts, P, (16,), to_cam), r"^size must be \(H, W\), two positive integers, got \(16,\)"),
        ((pts, P, (0, 32), to_cam), r"^size must be \(H, W\)"),
    ]
    for args, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            project_lidar(*args)


def test_a_splits_file_with_a_duplicate_index_is_refused_naming_the_file_and_the_duplicates(tmp_path):
    scipy_io = pytest.importorskip("scipy.io")
    path = tmp_path / "splits.mat"
    # 1 twice was quietly de-duplicated: a split of another size than the file lists
    scipy_io.savemat(path, {"trainNdxs": np.array([[1], [3], [1]]), "testNdxs": np.array([[2]])})
    with pytest.raises(ValueError, match=rf"trainNdxs in {re.escape(repr(str(path)))} must list each MATLAB 1-based "
                       r"index once, but 1 index\(es\) appear more than once: \[1\]"):  # fmt: skip
        read_nyu_splits(path, 3)


def test_a_calibration_file_with_a_duplicate_key_is_refused_naming_the_file_and_the_key(tmp_path):
    path = tmp_path / "000000.txt"
    p2 = " ".join(["7.0e+02", "0", "6.0e+02", "4.5e+01", "0", "7.0e+02", "1.7e+02", "0", "0", "0", "1", "0"])
    path.write_text(f"P0: {p2}\nP2: {p2}\nP2: {p2.replace('7.0e+02', '9.0e+02')}\nTr_velo_to_cam: {p2}\n")
    # the second P2 silently replaced the first
    with pytest.raises(ValueError, match=rf"calibration file {re.escape(repr(str(path)))} holds the entry 'P2' more "
                       "than once"):  # fmt: skip
        read_calib(path)


def test_kitti_velodyne_scan_and_object_calibration(tmp_path):
    from oasis_modules.data.formats import kitti_object_velo_to_camera, read_kitti_velodyne

    scan = np.arange(8, dtype=np.float32).reshape(2, 4)
    scan.tofile(tmp_path / "000000.bin")
    assert np.array_equal(read_kitti_velodyne(tmp_path / "000000.bin"), scan)
    scan[0, :3].tofile(tmp_path / "cut.bin")
    _assert_named_error(_raises_within(read_kitti_velodyne, tmp_path / "cut.bin"), ValueError, tmp_path / "cut.bin")
    r0 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    tr = np.hstack([np.eye(3), [[1.0], [2.0], [3.0]]])
    to_cam = kitti_object_velo_to_camera({"R0_rect": r0, "Tr_velo_to_cam": tr})
    assert np.allclose(to_cam @ [0.0, 0, 0, 1], [-2.0, 1, 3, 1])  # the LiDAR origin, rotated by R0_rect
