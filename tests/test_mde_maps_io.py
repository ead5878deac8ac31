import cv2
import numpy as np
import pytest

from oasis_modules.mde import atomic_write, read_map, write_map

MAP = np.random.default_rng(0).random((7, 11)).astype(np.float32) * 30


@pytest.mark.parametrize("suffix", [".npy", ".pfm"])
def test_lossless_formats_round_trip_exactly(tmp_path, suffix):
    path = write_map(tmp_path / f"m{suffix}", MAP)
    out = read_map(path)
    assert out.dtype == np.float32 and np.array_equal(out, MAP)


def test_png_round_trips_to_the_quantisation_step(tmp_path):
    write_map(tmp_path / "m.png", MAP, png_scale=256)
    raw = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == MAP.shape
    np.testing.assert_array_equal(raw, np.round(MAP * 256).astype(np.uint16))  # KITTI convention: metres * 256
    np.testing.assert_allclose(read_map(tmp_path / "m.png", png_scale=256), MAP, atol=0.5 / 256)


def test_pfm_agrees_with_opencv_in_both_directions(tmp_path):
    write_map(tmp_path / "ours.pfm", MAP)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "ours.pfm"), cv2.IMREAD_UNCHANGED), MAP)
    assert cv2.imwrite(str(tmp_path / "cv.pfm"), MAP)
    np.testing.assert_array_equal(read_map(tmp_path / "cv.pfm"), MAP)


def test_big_endian_pfm_is_read(tmp_path):
    data = b"Pf\n3 2\n1.0\n" + np.arange(6, dtype=">f4").tobytes()  # positive scale: big endian, bottom row first
    (tmp_path / "be.pfm").write_bytes(data)
    assert read_map(tmp_path / "be.pfm").tolist() == [[3.0, 4.0, 5.0], [0.0, 1.0, 2.0]]


def test_a_png_that_cannot_hold_the_values_is_refused_and_nothing_is_written(tmp_path):
    with pytest.raises(ValueError, match=r"do not fit a 16-bit PNG with png_scale=65535 .*use png_scale <= 2\d\d\d"):
        write_map(tmp_path / "m.png", MAP, png_scale=65535)
    with pytest.raises(ValueError, match=r"values in \[-1, 1\] do not fit"):
        write_map(tmp_path / "n.png", np.array([[-1.0, 1.0]]), png_scale=1)
    with pytest.raises(ValueError, match="needs png_scale"):
        write_map(tmp_path / "m.png", MAP)
    assert list(tmp_path.iterdir()) == []


def test_bad_maps_and_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="must be finite, but it holds 1 NaN/inf"):
        write_map(tmp_path / "m.npy", np.array([[1.0, np.nan]]))
    with pytest.raises(ValueError, match=r"must hold one \(H, W\) map, got an array of shape \(2, 3, 4\)"):
        write_map(tmp_path / "m.npy", np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match=r"must end in one of \('.npy', '.png', '.pfm'\)"):
        write_map(tmp_path / "m.tiff", MAP)
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="is not a plain numeric .npy array"):
        read_map(tmp_path / "obj.npy")  # never unpickled
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="must be a 16-bit single-channel PNG, got dtype uint8"):
        read_map(tmp_path / "rgb.png", png_scale=1)
    (tmp_path / "t.pfm").write_bytes(b"Pf\n4 4\n-1.0\n" + b"\0" * 8)
    with pytest.raises(ValueError, match="is truncated: 8 bytes of data for a 4 x 4 map"):
        read_map(tmp_path / "t.pfm")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_map(tmp_path / "none.npy")


def test_atomic_write_leaves_the_old_file_when_writing_fails(tmp_path):
    dest = tmp_path / "m.npy"
    write_map(dest, MAP)

    def broken(f):
        f.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(dest, broken)
    assert np.array_equal(read_map(dest), MAP)
    assert [p.name for p in tmp_path.iterdir()] == ["m.npy"]  # the temporary file is gone


def test_atomic_writes_get_the_usual_file_permissions(tmp_path):
    import os
    import stat

    from oasis_modules.mde.maps_io import FILE_MODE, atomic_write

    dest = atomic_write(tmp_path / "x.bin", lambda f: f.write(b"1"))
    assert stat.S_IMODE(os.stat(dest).st_mode) == FILE_MODE
    assert FILE_MODE & stat.S_IRGRP or os.umask(os.umask(0)) & stat.S_IRGRP  # readable unless the umask forbids it


_PFM_DATA = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], np.float32)  # as read: the top row first


@pytest.mark.parametrize(
    "header",
    [b"Pf\n3 2\n-1.0\n", b"Pf\r\n3 2\r\n-1.0\r\n", b"Pf\n3 2\n-1.0 \n", b"Pf \n3  2 \n-1.0\t \r\n", b"Pf 3 2 -1.0\n"],
    ids=["LF", "CRLF", "trailing space", "spaces and tabs", "one line"],
)
def test_pfm_header_line_endings_and_spaces_do_not_shift_the_data(tmp_path, header):
    path = tmp_path / "m.pfm"
    path.write_bytes(header + _PFM_DATA[::-1].astype("<f4").tobytes())
    np.testing.assert_array_equal(read_map(path), _PFM_DATA)


def test_pfm_with_more_data_than_its_header_declares_is_refused(tmp_path):
    path = tmp_path / "rgb.pfm"
    path.write_bytes(b"Pf\n3 2\n-1.0\n" + np.zeros((2, 3, 3), "<f4").tobytes())  # 3-channel data, a 'Pf' header
    with pytest.raises(ValueError, match=r"rgb\.pfm' holds 72 bytes of data, but its header declares a 3 x 2 single"):
        read_map(path)


def test_pfm_whose_scale_line_has_no_newline_is_refused_by_name(tmp_path):
    path = tmp_path / "cut.pfm"
    path.write_bytes(b"Pf\n3 2\n-1.0\r" + _PFM_DATA.astype("<f4").tobytes())
    with pytest.raises(ValueError, match=r"cut\.pfm' is not a PFM file or its header is cut"):
        read_map(path)
