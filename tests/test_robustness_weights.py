"""Issue 13, the weights: non-finite tensors, pickles with code, archives that inflate, checkpoints saved atomically.

Each test reproduces one case of the issue: (5) NaN / inf / bit-flipped weights, (11) the message for a refused
pickle, (12) archives whose declared sizes are far larger than any Depth Anything V2 checkpoint, (9) a checkpoint
save that fails half-way (a full disk).
"""

import errno
import json
import os
import pickle
import re
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import safetensors.torch
import torch
from _mde_helpers import random_model

from lightning_app.checkpoint_io import AtomicCheckpointIO
from lightning_app.commands.cli import main
from oasis_modules.mde import CheckpointError, convert_checkpoint, load_depth_anything_v2, read_state_dict, reading

TINY = "--data.dataset_args={kind: street, height: 48, width: 160, size: 12}"
QUIET = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false", "--trainer.logger=false"]


@pytest.fixture(scope="module")
def vits_sd():
    return random_model("vits", seed=5).state_dict()


def _save(sd, path):
    if path.suffix == ".safetensors":
        safetensors.torch.save_file(sd, path)
    else:
        torch.save(sd, path)
    return path


# (5) non-finite and bit-flipped weights ------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_nan_and_inf_weights_are_refused_naming_the_keys_the_count_and_the_file(vits_sd, tmp_path, suffix):
    sd = dict(vits_sd)
    bad = ["pretrained.cls_token", "pretrained.blocks.0.attn.qkv.weight", "pretrained.blocks.3.ls1.gamma"]
    bad += ["depth_head.projects.0.bias", "depth_head.scratch.output_conv2.2.bias"]
    for i, k in enumerate(bad):
        sd[k] = sd[k].clone()
        sd[k].view(-1)[0] = float("nan") if i % 2 == 0 else float("inf")
    path = _save(sd, tmp_path / f"depth_anything_v2_vits{suffix}")
    for read in (load_depth_anything_v2, read_state_dict):
        with pytest.raises(CheckpointError) as info:
            read(path)
        message = str(info.value)
        assert repr(str(path)) in message
        assert f"5 of {len(sd)} tensors hold values that are not finite" in message
        named = [i for i, k in enumerate(bad) if f"{k} (" in message]  # the first few, in the order of the file
        assert len(named) == 3 and message.endswith("; and 2 more.")
        for i in named:
            assert f"{bad[i]} ({sd[bad[i]].numel()} values: 1 {'NaN' if i % 2 == 0 else 'inf'})" in message
    with pytest.raises(CheckpointError, match="not finite"):
        convert_checkpoint(path, tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()


def _corrupt(path, tensor, edit):
    """Edit the 4 bytes of the first value of the float32 ``tensor`` where it lies in the file (stored as is)."""
    data = bytearray(path.read_bytes())
    raw = tensor.contiguous().numpy().tobytes()
    at = data.find(raw)
    assert at > 0 and data.find(raw, at + 1) < 0
    data[at : at + 4] = edit(bytearray(data[at : at + 4]))
    path.write_bytes(bytes(data))


def _flip_top_exponent_bit(value):
    value[3] ^= 0x40  # little endian: byte 3 holds the sign and the top 7 exponent bits
    return value


def _flip_to_nan(value):
    value[3] |= 0x7F  # every exponent bit set, and a mantissa bit: NaN
    value[2] |= 0xC0
    return value


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_a_bit_flip_in_the_tensor_data_is_refused(vits_sd, tmp_path, suffix):
    key = "pretrained.blocks.2.norm1.bias"
    path = _save(vits_sd, tmp_path / f"flipped{suffix}")
    _corrupt(path, vits_sd[key], _flip_top_exponent_bit)  # |x| * 2**128: about 1e36, finite
    expected = rf"1 of {len(vits_sd)} tensors hold .*: {key} \(384 values: 1 beyond ±1e\+10\)"
    with pytest.raises(CheckpointError, match=expected):
        load_depth_anything_v2(path)
    path = _save(vits_sd, tmp_path / f"nan{suffix}")
    _corrupt(path, vits_sd[key], _flip_to_nan)
    with pytest.raises(CheckpointError, match=rf"{key} \(384 values: 1 NaN\)"):
        load_depth_anything_v2(path)


def test_finite_weights_of_any_dtype_and_integer_or_empty_tensors_load(vits_sd, tmp_path):
    half = {k: v.half() for k, v in vits_sd.items()}
    torch.save(half, tmp_path / "half.pth")
    assert load_depth_anything_v2(tmp_path / "half.pth").encoder == "vits"
    extra = {"w": torch.randn(3), "step": torch.tensor(2**62), "empty": torch.zeros(0), "flag": torch.ones(2).bool()}
    torch.save(extra, tmp_path / "extra.pth")
    assert read_state_dict(tmp_path / "extra.pth").keys() == extra.keys()


# (11) pickles with code: say what was refused, never advise weights_only=False ---------------------------------------


class _Call:
    """Unpickling this calls ``func(*args)``: the shape of a malicious checkpoint."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def _payloads(marker):
    touch = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    return {
        "os.system": _Call(os.system, f"touch {marker}"),
        "builtins.eval": _Call(eval, touch),
        "subprocess.Popen": _Call(subprocess.Popen, [sys.executable, "-c", touch]),
    }


def _write(path, payload, layout):
    if layout == "zip":  # the zip layout of torch.save, the payload beside real tensors
        torch.save({"model": {"w": torch.zeros(2)}, "hook": payload}, path)
    elif layout == "legacy":  # the pre-1.6 layout of torch.save (a sequence of pickles)
        torch.save({"model": {"w": torch.zeros(2)}, "hook": payload}, path, _use_new_zipfile_serialization=False)
    else:  # a bare pickle named .pth, of the protocol torch.save uses (2) or of a newer one (framed, 4)
        path.write_bytes(pickle.dumps({"hook": payload}, protocol=2 if layout == "pickle2" else 4))
    return path


@pytest.mark.parametrize("layout", ["zip", "legacy", "pickle2", "pickle4"])
@pytest.mark.parametrize("target", ["os.system", "builtins.eval", "subprocess.Popen"])
def test_a_pickle_with_code_is_refused_with_what_it_asked_for_and_nothing_runs(tmp_path, layout, target):
    proof = tmp_path / "proof"
    result = pickle.loads(pickle.dumps(_payloads(proof)[target], protocol=2))  # an unsafe load runs it
    if isinstance(result, subprocess.Popen):
        result.wait(timeout=60)
    assert proof.exists()
    marker = tmp_path / "pwned"
    path = _write(tmp_path / f"evil_{layout}.pth", _payloads(marker)[target], layout)
    for read in (load_depth_anything_v2, read_state_dict):
        with pytest.raises(CheckpointError) as info:
            read(path)
        message = str(info.value)
        assert message.startswith(f"{str(path)!r} was refused: ")
        assert f"wants to call {target}, which can run any code" in message
        assert "Nothing in it was run" in message
        assert "weights_only" not in message and "trust" not in message  # no advice to load it unsafely
    assert not marker.exists()


def test_an_unknown_object_in_a_pickle_is_named_and_not_called_code(tmp_path):
    import argparse

    torch.save({"w": torch.zeros(1), "hparams": argparse.Namespace(lr=1.0)}, tmp_path / "train.ckpt")
    with pytest.raises(CheckpointError) as info:
        read_state_dict(tmp_path / "train.ckpt")
    message = str(info.value)
    assert "asks for argparse.Namespace, which is not a tensor or a plain container" in message
    assert "Nothing in it was run" in message and "weights_only" not in message


def test_a_broken_file_is_called_broken_without_the_unsafe_advice(tmp_path):
    (tmp_path / "t.pth").write_bytes(b"not a checkpoint")
    (tmp_path / "p.pth").write_bytes(pickle.dumps([1, 2], protocol=4))
    for name in ("t.pth", "p.pth"):
        with pytest.raises(CheckpointError, match="could not be read as a PyTorch checkpoint") as info:
            read_state_dict(tmp_path / name)
        assert "weights_only" not in str(info.value) and "trust" not in str(info.value)


# (12) archives that declare far more than any Depth Anything V2 checkpoint ------------------------------------------


def _refuse_torch_load(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("torch.load was reached: the archive was inflated")

    monkeypatch.setattr(torch, "load", fail)


def _declare(path, entry, size):
    """Rewrite the sizes a zip declares for ``entry`` (central directory and local header), leaving the data."""
    data = bytearray(path.read_bytes())
    name = entry.encode()
    for signature, size_at, name_at in ((b"PK\x01\x02", 24, 46), (b"PK\x03\x04", 22, 30)):
        at = data.find(signature)
        while at >= 0:
            if data[at + name_at : at + name_at + len(name)] == name:
                data[at + size_at : at + size_at + 4] = struct.pack("<I", size)
            at = data.find(signature, at + 1)
    path.write_bytes(bytes(data))


def _deflated_copy(src, dst):
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as out:
        for info in z.infolist():
            out.writestr(info.filename, z.read(info.filename))
    return dst


def test_a_zip_whose_directory_declares_gigabytes_is_refused_before_it_is_inflated(tmp_path, monkeypatch):
    torch.save({"w": torch.zeros(4096)}, tmp_path / "small.pth")
    path = _deflated_copy(tmp_path / "small.pth", tmp_path / "bomb.pth")
    assert read_state_dict(path)["w"].shape == (4096,)  # a deflated archive of sane size still loads
    entry = next(i.filename for i in zipfile.ZipFile(path).infolist() if i.filename.endswith("/data/0"))
    _declare(path, entry, 3 << 30)
    assert zipfile.ZipFile(path).getinfo(entry).file_size == 3 << 30 and path.stat().st_size < 4096
    _refuse_torch_load(monkeypatch)
    with pytest.raises(CheckpointError) as info:
        read_state_dict(path)
    message = str(info.value)
    declared = sum(i.file_size for i in zipfile.ZipFile(path).infolist())
    assert repr(str(path)) in message
    assert f"compressed entries would inflate to {declared:,} bytes from {path.stat().st_size:,}" in message
    assert f"{reading.MAX_INFLATED_BYTES:,}" in message


def test_a_checkpoint_larger_than_the_bound_is_refused_with_both_sizes(vits_sd, tmp_path, monkeypatch):
    small = {"pretrained.cls_token": vits_sd["pretrained.cls_token"]}
    monkeypatch.setattr(reading, "MAX_CHECKPOINT_BYTES", 1000)
    paths = [_save(small, tmp_path / "a.pth"), _save(small, tmp_path / "a.safetensors")]
    torch.save(small, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    paths.append(tmp_path / "legacy.pth")
    _refuse_torch_load(monkeypatch)
    for path in paths:
        with pytest.raises(
            CheckpointError, match=r"(declares|holds) [\d,]+ bytes of data, more than the 1,000 bytes"
        ) as info:
            read_state_dict(path)
        assert repr(str(path)) in str(info.value)


def test_a_stored_zip_entry_that_declares_more_than_it_holds_is_refused(tmp_path, monkeypatch):
    path = tmp_path / "w.pth"
    torch.save({"w": torch.zeros(16)}, path)
    entry = next(i.filename for i in zipfile.ZipFile(path).infolist() if i.filename.endswith("/data/0"))
    _declare(path, entry, 1 << 31)
    _refuse_torch_load(monkeypatch)
    with pytest.raises(CheckpointError, match=rf"entry {entry!r} declares {1 << 31:,} bytes but stores 64"):
        read_state_dict(path)


def _safetensors_header(path):
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def _with_header(path, header, body):
    blob = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + body)
    return path


def test_safetensors_whose_header_disagrees_with_the_file_size_is_refused(tmp_path):
    path = _save({"a": torch.zeros(256), "b": torch.ones(8)}, tmp_path / "w.safetensors")
    header, body = _safetensors_header(path)
    truncated = _with_header(tmp_path / "cut.safetensors", header, body[:-100])
    with pytest.raises(
        CheckpointError, match=f"declares {len(body):,} bytes of tensor data .* holds {len(body) - 100:,}"
    ):
        read_state_dict(truncated)
    header["a"]["shape"] = [1 << 40]  # a shape far larger than the bytes given for it
    lying = _with_header(tmp_path / "lying.safetensors", header, body)
    with pytest.raises(CheckpointError, match=rf"tensor 'a' .*shape \[{1 << 40}\].* {(1 << 40) * 4:,} bytes.* 1,024"):
        read_state_dict(lying)
    huge = tmp_path / "huge.safetensors"
    huge.write_bytes(struct.pack("<Q", 1 << 40) + b"{}")
    with pytest.raises(CheckpointError, match=f"header of {1 << 40:,} bytes, but the file has {huge.stat().st_size}"):
        read_state_dict(huge)


# (9) checkpoints are saved atomically --------------------------------------------------------------------------------


def _half_then_full_disk(obj, f, *args, **kwargs):
    half = b"PK\x03\x04 half a checkpoint"
    if isinstance(f, (str, os.PathLike)):
        Path(f).write_bytes(half)
    else:
        f.write(half)
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_save_that_fails_keeps_the_previous_checkpoint_and_leaves_no_temporary(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    last = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "w": torch.arange(4.0)}, last)  # the folder is made
    good = last.read_bytes()
    monkeypatch.setattr(torch, "save", _half_then_full_disk)
    for target in (last, last.with_name("step=2.ckpt")):
        with pytest.raises(
            OSError, match=re.escape(f"could not save the checkpoint {str(target)!r} (No space")
        ) as info:
            io.save_checkpoint({"global_step": 2, "w": torch.zeros(4)}, target)
        assert info.value.errno == errno.ENOSPC
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.ckpt"]  # no temporary, no half step=2.ckpt

    def interrupted(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 part")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"global_step": 3}, last)
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.ckpt"]
    assert last.read_bytes() == good
    monkeypatch.undo()
    assert torch.load(last, weights_only=True)["global_step"] == 1
    with pytest.raises(TypeError, match="storage_options"):
        io.save_checkpoint({}, last, storage_options={"a": 1})


def test_a_save_replaces_the_file_in_place_with_the_usual_permissions(tmp_path):
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"global_step": 1}, path)
    io.save_checkpoint({"global_step": 2}, path)
    assert torch.load(path, weights_only=True)["global_step"] == 2
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]


def test_a_real_fit_saves_through_the_atomic_plugin_and_its_checkpoint_loads(tmp_path, monkeypatch):
    saved = []
    original = AtomicCheckpointIO.save_checkpoint

    def spy(self, checkpoint, path, storage_options=None):
        saved.append(Path(path).name)
        return original(self, checkpoint, path, storage_options)

    monkeypatch.setattr(AtomicCheckpointIO, "save_checkpoint", spy)
    out = tmp_path / "fit"
    code = main(["fit", "--config", "synthetic_street_1shot", TINY, "--trainer.max_steps=2",
                 "--data.steps_per_epoch=1", f"--trainer.default_root_dir={out}",
                 f"--data.subset_dir={tmp_path / 'subsets'}", *QUIET])  # fmt: skip
    assert code == 0
    assert "last.ckpt" in saved and "step=2.ckpt" in saved
    last = next(out.rglob("last.ckpt"))
    assert torch.load(last, map_location="cpu", weights_only=False)["global_step"] == 2
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


@pytest.fixture
def tiny_tmpfs(tmp_path):
    """A real 256 KiB tmpfs (needs root and a kernel that allows the mount; skipped otherwise)."""
    import shutil
    import subprocess

    mount = tmp_path / "tmpfs"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], capture_output=True)


def test_a_full_disk_keeps_the_previous_checkpoint(tiny_tmpfs):
    io = AtomicCheckpointIO()
    last = tiny_tmpfs / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "w": torch.arange(1000.0)}, last)  # 4 KB: fits
    good = last.read_bytes()
    with pytest.raises(OSError) as info:  # 400 KB: the real disk is full half-way
        io.save_checkpoint({"global_step": 2, "w": torch.zeros(100_000)}, last)
    assert info.value.errno == errno.ENOSPC and str(last) in str(info.value)
    assert sorted(p.name for p in tiny_tmpfs.iterdir()) == ["last.ckpt"] and last.read_bytes() == good
    assert torch.load(last, weights_only=True)["global_step"] == 1


# OASIS-DC checkpoints: finite weights, keys that fit, one checker for every command -----------------------------------


@pytest.fixture
def oasis_ckpt(tmp_path):
    """A checkpoint as ``oasis-dc fit`` saves one (its state dict and hyper-parameters), and a writer of variants."""
    from lightning_app.module import OASISLitModule

    module = OASISLitModule(d_max=20.0)
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": "2.5.0", "global_step": 3}  # fmt: skip

    def write(name, edit=None):
        state = {k: v.clone() for k, v in ckpt["state_dict"].items()}
        if edit is not None:
            edit(state)
        path = tmp_path / name
        torch.save({**ckpt, "state_dict": state}, path)
        return path

    return write


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e36])
def test_an_oasis_checkpoint_with_a_bad_weight_is_refused_naming_the_file_and_the_key(oasis_ckpt, value):
    from lightning_app.checkpoint_io import check_checkpoint, load_checkpoint

    key = "model.head.encoder.0.0.weight"
    path = oasis_ckpt("bad.ckpt", lambda sd: sd[key].view(-1).__setitem__(3, value))
    for read in (load_checkpoint, check_checkpoint):
        with pytest.raises(CheckpointError, match=rf"checkpoint {re.escape(repr(str(path)))} is corrupt: 1 of \d+ "
                           rf"tensors .*{re.escape(key)}"):  # fmt: skip
            read(path)


def test_an_oasis_checkpoint_that_does_not_fit_names_the_keys(oasis_ckpt):
    from lightning_app.checkpoint_io import check_checkpoint, load_checkpoint

    missing = oasis_ckpt("missing.ckpt", lambda sd: sd.pop("model.head.residual.weight"))
    with pytest.raises(ValueError, match=r"does not fit this oasis-dc: 1 missing key\(s\): 'model\.head\.residual\."
                       r"weight'") as info:  # fmt: skip
        load_checkpoint(missing)
    assert str(missing) in str(info.value) and "Error(s) in loading" not in str(info.value)

    def extra(sd):
        sd["model.head.extra"] = torch.zeros(2)

    with pytest.raises(ValueError, match=r"1 unexpected key\(s\): 'model\.head\.extra'"):
        check_checkpoint(oasis_ckpt("extra.ckpt", extra))

    def reshaped(sd):
        sd["model.head.residual.bias"] = torch.zeros(2)

    with pytest.raises(ValueError, match=r"1 tensor\(s\) of another shape: 'model\.head\.residual\.bias' \(the "
                       r"checkpoint's \(2,\), this model's \(1,\)\)"):  # fmt: skip
        check_checkpoint(oasis_ckpt("reshaped.ckpt", reshaped))


def test_check_checkpoint_returns_the_checkpoint_it_checked(oasis_ckpt):
    from lightning_app.checkpoint_io import check_checkpoint, load_checkpoint

    path = oasis_ckpt("good.ckpt")
    ckpt = check_checkpoint(path)
    assert ckpt["global_step"] == 3 and "model_spec" in ckpt["hyper_parameters"]
    module = load_checkpoint(path)
    assert not module.training
    for k, v in module.state_dict().items():
        assert torch.equal(v, ckpt["state_dict"][k])


def test_a_checkpoint_save_removes_stale_temporaries_of_our_own(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    stale = folder / ".last.ckpt.abcd1234.tmp"  # a save killed two hours ago
    young = folder / ".step=2.ckpt.0123abcd.tmp"  # a save that may still be running
    other = folder / "notes.tmp"  # not ours
    for p in (stale, young, other):
        p.write_bytes(b"PK\x03\x04 part")
    old = time.time() - 2 * 3600
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    AtomicCheckpointIO().save_checkpoint({"global_step": 1}, folder / "last.ckpt")
    assert sorted(p.name for p in folder.iterdir()) == sorted([young.name, other.name, "last.ckpt"])


def test_a_save_into_a_new_run_folder_sweeps_the_earlier_runs_checkpoint_folders(tmp_path):
    runs = tmp_path / "lightning_logs"
    earlier = runs / "version_0" / "checkpoints"
    earlier.mkdir(parents=True)
    stale = earlier / ".last.ckpt.abcd1234.tmp"  # a save killed two hours ago, in the earlier run
    young = earlier / ".step=2.ckpt.0123abcd.tmp"  # may still be running
    kept = earlier / "last.ckpt"
    for p in (stale, young, kept):
        p.write_bytes(b"PK\x03\x04 part")
    old = time.time() - 2 * 3600
    for p in (stale, kept):
        os.utime(p, (old, old))
    AtomicCheckpointIO().save_checkpoint({"global_step": 1}, runs / "version_1" / "checkpoints" / "last.ckpt")
    assert sorted(p.name for p in earlier.iterdir()) == sorted([young.name, kept.name])
    assert (runs / "version_1" / "checkpoints" / "last.ckpt").is_file()


def test_the_recipe_saves_its_selection_checkpoints_atomically(tmp_path, monkeypatch):
    from lightning_app.recipe import finetune

    saved = []
    original = AtomicCheckpointIO.save_checkpoint

    def spy(self, checkpoint, path, storage_options=None):
        saved.append(Path(path).name)
        return original(self, checkpoint, path, storage_options)

    monkeypatch.setattr(AtomicCheckpointIO, "save_checkpoint", spy)
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    stale = folder / ".epoch=0-step=1.ckpt.abcd1234.tmp"
    stale.write_bytes(b"PK\x03\x04 part")
    old = time.time() - 2 * 3600
    os.utime(stale, (old, old))
    pool = {"kind": "indoor", "height": 32, "width": 48, "size": 6, "seed": 1}
    finetune(4, pool, 1, tmp_path, steps=2, crop=(16, 16), validations=1)
    assert saved and all(name.endswith(".ckpt") for name in saved)
    assert not stale.exists() and list(folder.glob("*.ckpt"))


def _with_adam_state(module):
    """The ``optimizer_states`` and ``lr_schedulers`` entries Lightning saves, after one real AdamW step."""
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    sum(p.sum() for p in params).backward()
    opt.step()
    sched.step()
    opt.zero_grad()
    return {"optimizer_states": [opt.state_dict()], "lr_schedulers": [sched.state_dict()]}


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_an_oasis_checkpoint_with_a_bad_optimizer_state_is_refused_naming_the_file_and_the_state_key(tmp_path, value):
    from lightning_app.checkpoint_io import check_checkpoint, load_checkpoint
    from lightning_app.module import OASISLitModule

    module = OASISLitModule(d_max=20.0)
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": "2.5.0", "global_step": 1, **_with_adam_state(module)}  # fmt: skip
    good = tmp_path / "good.ckpt"
    torch.save(ckpt, good)
    assert check_checkpoint(good)["optimizer_states"][0]["state"][3]["exp_avg"].isfinite().all()
    ckpt["optimizer_states"][0]["state"][3]["exp_avg"].view(-1)[0] = value
    bad = tmp_path / "bad.ckpt"
    torch.save(ckpt, bad)
    for read in (check_checkpoint, load_checkpoint):
        expected = (rf"checkpoint {re.escape(repr(str(bad)))} is corrupt: .*training state.*optimizer_states\[0\] "
                    r"state of parameter 3, exp_avg \(\d+ values: 1 (NaN|inf)\)")  # fmt: skip
        with pytest.raises(CheckpointError, match=expected):
            read(bad)
    ckpt["optimizer_states"][0]["state"][3]["exp_avg"].view(-1)[0] = 0.0
    ckpt["optimizer_states"][0]["param_groups"][0]["lr"] = float("nan")
    torch.save(ckpt, bad)
    with pytest.raises(CheckpointError, match=r"optimizer_states\[0\] param_groups\[0\], lr \(the value nan\)"):
        check_checkpoint(bad)


def test_resuming_a_fit_from_a_checkpoint_with_a_nan_adam_moment_is_refused_before_training(tmp_path, capsys):
    out = tmp_path / "fit"
    args = ["fit", "--config", "synthetic_street_1shot", TINY, "--trainer.max_steps=2", "--data.steps_per_epoch=1",
            f"--trainer.default_root_dir={out}", f"--data.subset_dir={tmp_path / 'subsets'}", *QUIET]  # fmt: skip
    assert main(args) == 0
    last = next(out.rglob("last.ckpt"))
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    key = next(iter(ckpt["optimizer_states"][0]["state"]))
    ckpt["optimizer_states"][0]["state"][key]["exp_avg"].view(-1)[0] = float("nan")
    bad = tmp_path / "nan_adam.ckpt"
    torch.save(ckpt, bad)
    before = last.read_bytes()
    capsys.readouterr()
    assert main([*args, "--trainer.max_steps=4", f"--ckpt_path={bad}"]) != 0
    err = capsys.readouterr().err
    assert re.search(rf"--ckpt_path: checkpoint {re.escape(repr(str(bad)))} is corrupt: .*optimizer_states\[0\] "
                     rf"state of parameter {key}, exp_avg \(\d+ values: 1 NaN\)", err), err  # fmt: skip
    assert last.read_bytes() == before  # nothing trained, nothing saved


# weights stored as integer or bool tensors: refused by dtype, never cast ---------------------------------------------


@pytest.mark.parametrize("dtype", [torch.int64, torch.bool], ids=["int64", "bool"])
def test_an_oasis_checkpoint_with_an_integer_or_bool_weight_is_refused_naming_key_dtype_and_file(
    oasis_ckpt, dtype, tmp_path, capsys
):
    from lightning_app.checkpoint_io import check_checkpoint, load_checkpoint

    key = "model.head.encoder.0.0.weight"
    path = oasis_ckpt("int.ckpt", lambda sd: sd.__setitem__(key, sd[key].round().to(dtype)))
    pattern = (
        rf"checkpoint {re.escape(repr(str(path)))} holds 1 tensor\(s\) whose dtype does not fit the model's: "
        rf"{re.escape(key)} \({re.escape(str(dtype))} in the file, the model's torch\.float32\)"
    )
    for read in (load_checkpoint, check_checkpoint):
        with pytest.raises(CheckpointError, match=pattern):
            read(path)
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "rgb.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    sparse = np.zeros((24, 32), np.uint16)
    sparse[::3, ::2] = 256 * 10
    cv2.imwrite(str(tmp_path / "lidar.png"), sparse)
    np.save(tmp_path / "rel.npy", rng.random((24, 32)).astype(np.float32) + 0.5)
    args = ["--image", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / "lidar.png"), "--relative",
            str(tmp_path / "rel.npy"), "--checkpoint", str(path), "--out", str(tmp_path / "d.png")]  # fmt: skip
    assert main(["complete", *args]) == 2
    assert not (tmp_path / "d.png").exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "dtype does not fit" in err


def test_a_half_precision_oasis_checkpoint_still_loads(oasis_ckpt):
    from lightning_app.checkpoint_io import load_checkpoint

    path = oasis_ckpt("half.ckpt", lambda sd: sd.update({k: v.half() for k, v in sd.items() if v.is_floating_point()}))
    assert load_checkpoint(path) is not None


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_depth_anything_weights_with_integer_tensors_are_refused_by_load_and_convert(vits_sd, tmp_path, suffix):
    key = "depth_head.scratch.output_conv2.2.weight"
    sd = {**vits_sd, key: vits_sd[key].round().to(torch.int32)}
    path = _save(sd, tmp_path / f"int{suffix}")
    pattern = rf"holds 1 tensor\(s\) whose dtype does not fit the model's: {re.escape(key)} \(torch\.int32 in the file"
    with pytest.raises(CheckpointError, match=pattern):
        load_depth_anything_v2(path)
    with pytest.raises(CheckpointError, match=pattern):
        convert_checkpoint(path, tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()


@pytest.mark.parametrize("value", ["abc", "nan", "-5", "inf"])
def test_safetensors_metadata_with_a_bad_range_is_refused_naming_the_file(vits_sd, tmp_path, value, capsys):
    path = tmp_path / "metric.safetensors"
    safetensors.torch.save_file(vits_sd, path, metadata={"kind": "metric", "max_depth": value})
    pattern = rf"{re.escape(repr(str(path)))}: its safetensors metadata gives the metric range as '{re.escape(value)}'"
    with pytest.raises(CheckpointError, match=pattern):
        load_depth_anything_v2(path)
    assert main(["convert-weights", str(path), str(tmp_path / "out.safetensors")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gives the metric range as" in err and str(path) in err
