"""The package's one atomic writer (``oasis_modules/_files.py``), and the commands' outputs written through it."""

import errno
import os

import cv2
import numpy as np
import pytest

from lightning_app.commands.cli import main
from oasis_modules import _files


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_overwrite_false_never_replaces_a_file_that_appeared_while_writing(tmp_path):
    dest = tmp_path / "out.bin"

    def racing(f):
        f.write(b"ours")
        dest.write_bytes(b"the other run's")  # a second writer finishes first

    with pytest.raises(FileExistsError, match=r"out\.bin' exists \(written meanwhile by another run\?\)") as info:
        _files.atomic_write(dest, racing, overwrite=False)
    assert info.value.errno == errno.EEXIST and info.value.filename == str(dest)
    assert dest.read_bytes() == b"the other run's" and _leftovers(tmp_path) == []
    _files.atomic_write(dest, lambda f: f.write(b"ours"))  # the default replaces, atomically
    assert dest.read_bytes() == b"ours"
    _files.atomic_write(tmp_path / "new.bin", lambda f: f.write(b"x"), overwrite=False)
    assert (tmp_path / "new.bin").read_bytes() == b"x" and _leftovers(tmp_path) == []


def test_without_hard_links_the_name_is_claimed_exclusively(tmp_path, monkeypatch):
    def no_links(src, dst):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(_files.os, "link", no_links)
    _files.atomic_write(tmp_path / "a.bin", lambda f: f.write(b"a"), overwrite=False)
    assert (tmp_path / "a.bin").read_bytes() == b"a"
    with pytest.raises(FileExistsError, match="not replaced"):
        _files.atomic_write(tmp_path / "a.bin", lambda f: f.write(b"b"), overwrite=False)
    assert (tmp_path / "a.bin").read_bytes() == b"a" and _leftovers(tmp_path) == []
    assert oct(os.stat(tmp_path / "a.bin").st_mode & 0o777) == oct(_files.FILE_MODE)


@pytest.fixture
def frame(tmp_path):
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "rgb.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    sparse = np.zeros((24, 32), np.uint16)
    sparse[::3, ::2] = 256 * 10
    cv2.imwrite(str(tmp_path / "lidar.png"), sparse)
    return ["complete", "--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "lidar.png"),
            "--method", "laplace", "--out", str(tmp_path / "d.png")]  # fmt: skip


def _status(argv) -> int:
    """The exit status of ``oasis-dc argv``: returned, or raised by argparse's exit for a usage error."""
    try:
        return main(argv)
    except SystemExit as exit_:
        return exit_.code


def _appearing(monkeypatch, path, on_call):
    """Make ``path`` appear (another run's bytes) when the ``on_call``-th PNG is encoded: after the checks."""
    import lightning_app.writer as writer

    encode, calls = writer.cv2.imencode, []

    def imencode(*args, **kwargs):
        calls.append(1)
        if len(calls) == on_call:
            path.write_bytes(b"the other run's")
        return encode(*args, **kwargs)

    monkeypatch.setattr(writer.cv2, "imencode", imencode)


def test_complete_does_not_replace_a_result_that_appeared_while_it_worked(frame, tmp_path, monkeypatch, capsys):
    _appearing(monkeypatch, tmp_path / "d.png", on_call=1)
    assert _status(frame) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "appeared while this run worked" in err and "--overwrite" in err
    assert (tmp_path / "d.png").read_bytes() == b"the other run's" and not (tmp_path / "d_preview.png").exists()


def test_complete_leaves_no_map_without_its_preview(frame, tmp_path, monkeypatch, capsys):
    _appearing(monkeypatch, tmp_path / "d_preview.png", on_call=2)
    assert _status(frame) == 2
    assert "cannot write the preview" in capsys.readouterr().err
    assert not (tmp_path / "d.png").exists()  # a rerun finds nothing it would refuse to replace
    monkeypatch.undo()
    (tmp_path / "d_preview.png").unlink()
    assert main(frame) == 0 and (tmp_path / "d.png").exists() and (tmp_path / "d_preview.png").exists()
    assert main([*frame, "--overwrite"]) == 0


def test_the_prediction_writer_does_not_replace_a_map_that_appeared_meanwhile(tmp_path, monkeypatch):
    import torch

    from lightning_app.writer import DepthPredictionWriter

    writer = DepthPredictionWriter(output_dir=str(tmp_path), preview=False)
    _appearing(monkeypatch, tmp_path / "f.png", on_call=1)
    with pytest.raises(FileExistsError, match="not replaced"):
        writer.write_on_batch_end(None, None, {"depth": torch.ones(1, 1, 4, 4), "key": ["f"]}, None, {}, 0, 0)
    assert (tmp_path / "f.png").read_bytes() == b"the other run's"


def test_a_npz_archive_named_npy_is_called_an_archive(tmp_path):
    from oasis_modules.mde import read_map

    path = tmp_path / "map.npy"
    with open(path, "wb") as f:
        np.savez(f, depth=np.ones((4, 4), np.float32))
    with pytest.raises(ValueError, match=r"map\.npy' is a \.npz archive \(a zip of arrays\), not a \.npy array"):
        read_map(path)


@pytest.mark.parametrize("kind", ["fifo", "device", "dangling link"])
def test_an_input_that_is_no_regular_file_is_named_as_such(frame, tmp_path, capsys, kind):
    odd = tmp_path / "odd.png"
    if kind == "fifo":
        os.mkfifo(odd)
    elif kind == "device":
        odd.symlink_to("/dev/zero")
    else:
        odd.symlink_to(tmp_path / "gone.png")
    argv = list(frame)
    argv[argv.index("--image") + 1] = str(odd)
    assert _status(argv) == 2
    err = capsys.readouterr().err
    expected = (
        "does not exist (a link to a file that does not exist)"
        if kind == "dangling link"
        else ("is not a regular file (a pipe or a device)")
    )
    assert err.count("\n") == 1 and expected in err


@pytest.mark.parametrize(
    ("out", "message"),
    [("d.jpg", "expected a file name ending in .png (a 16-bit PNG is written), got .jpg"),
     ("d", "expected a file name ending in .png (a 16-bit PNG is written), got no suffix"),
     ("newdir/", "'newdir/' names a folder; expected a file name ending in .png")],
)  # fmt: skip
def test_complete_refuses_an_out_that_is_no_png_file_name(frame, tmp_path, capsys, out, message):
    argv = list(frame)
    argv[argv.index("--out") + 1] = str(tmp_path / out) + ("/" if out.endswith("/") else "")
    assert _status(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "argument --out: " in err and message.split("'")[-1] in err
    assert not list(tmp_path.glob("d*")) and not (tmp_path / "newdir").exists()


@pytest.mark.parametrize("device", ["meta", "mps", "cuda:7", "quantum"])
def test_complete_and_precompute_refuse_a_device_this_process_lacks(frame, tmp_path, capsys, device):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has that device")
    if device == "mps" and torch.backends.mps.is_available():
        pytest.skip("this machine has that device")
    assert _status([*frame, "--device", device]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--device {device}" in err.replace(f"'{device}'", device)
    weights = tmp_path / "w.pth"
    weights.write_bytes(b"x")
    argv = ["precompute-mde", "--weights", str(weights), "--images", str(tmp_path), "--out", str(tmp_path / "m")]
    assert _status([*argv, "--device", device]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--device" in err and "Traceback" not in err
