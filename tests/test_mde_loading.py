import hashlib
import pickle
import re

import pytest
import safetensors.torch
import torch
from _mde_helpers import meta_model, random_model

from oasis_modules.mde import (
    CheckpointError,
    convert_checkpoint,
    detect_encoder,
    file_sha256,
    load_depth_anything_v2,
    read_state_dict,
)

X = torch.randn(1, 3, 28, 42, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def vits():
    return random_model("vits", seed=11)


@pytest.fixture(scope="module")
def files(vits, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt")
    sd = vits.state_dict()
    torch.save(sd, folder / "depth_anything_v2_vits.pth")
    safetensors.torch.save_file(sd, folder / "depth_anything_v2_vits.safetensors")
    return folder


def _same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k].float(), sb[k].float()) for k in sa)


@pytest.mark.parametrize("name", ["depth_anything_v2_vits.pth", "depth_anything_v2_vits.safetensors"])
def test_round_trip_gives_the_same_frozen_model(vits, files, name):
    model = load_depth_anything_v2(files / name)
    assert model.encoder == "vits" and model.kind == "relative"  # detected from the shapes
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    assert _same_weights(model, vits)
    with torch.no_grad():
        torch.testing.assert_close(model(X), vits(X), rtol=0, atol=0)


def test_wrapped_and_ddp_prefixed_checkpoints_load(vits, tmp_path):
    sd = vits.state_dict()
    torch.save({"model": {f"module.{k}": v for k, v in sd.items()}, "epoch": 7, "lr": 1e-4}, tmp_path / "a.pth")
    torch.save({"state_dict": {f"model.{k}": v for k, v in sd.items()}, "global_step": 3}, tmp_path / "b.pt")
    for name in ("a.pth", "b.pt"):
        assert _same_weights(load_depth_anything_v2(tmp_path / name, encoder="vits"), vits)


def test_device_and_dtype_are_applied(files):
    model = load_depth_anything_v2(files / "depth_anything_v2_vits.pth", device="cpu", dtype=torch.bfloat16)
    assert {p.dtype for p in model.parameters()} == {torch.bfloat16}
    assert {p.device.type for p in model.parameters()} == {"cpu"}
    with pytest.raises(ValueError, match="dtype must be a floating torch.dtype.*got torch.int8"):
        load_depth_anything_v2(files / "depth_anything_v2_vits.pth", dtype=torch.int8)
    with pytest.raises(ValueError, match="device must name a torch device.*got 'gpu0'"):
        load_depth_anything_v2(files / "depth_anything_v2_vits.pth", device="gpu0")


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl", "vitg"])
def test_encoder_is_detected_from_the_shapes(encoder):
    assert detect_encoder(meta_model(encoder).state_dict()) == encoder


def test_a_wrongly_named_encoder_says_which_one_the_file_holds(files):
    with pytest.raises(CheckpointError, match=r"encoder='vitl' does not match .*the file holds a 'vits' model"):
        load_depth_anything_v2(files / "depth_anything_v2_vits.pth", encoder="vitl")


def test_a_file_that_is_no_depth_anything_checkpoint_is_named_so(tmp_path):
    torch.save({"conv.weight": torch.zeros(2, 2)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match=r"does not look like Depth Anything V2.*\['conv.weight'\]"):
        load_depth_anything_v2(tmp_path / "other.pth")
    sd = {"pretrained.cls_token": torch.zeros(1, 1, 512), "pretrained.blocks.0.norm1.weight": torch.ones(512)}
    with pytest.raises(CheckpointError, match="a ViT 512 wide with 1 blocks, none of \\(vits: 384 wide, vitb: 768"):
        detect_encoder(sd)


def test_a_missing_block_is_reported_by_the_key_check(vits, tmp_path):
    sd = {k: v for k, v in vits.state_dict().items() if not k.startswith("pretrained.blocks.11.")}
    torch.save(sd, tmp_path / "short.pth")
    expected = r"missing \(14\):\n    pretrained\.blocks\.\*: 14 key\(s\), e\.g\. pretrained\.blocks\.11"
    with pytest.raises(CheckpointError, match=expected):
        load_depth_anything_v2(tmp_path / "short.pth")


def test_strict_mismatch_groups_keys_by_prefix_with_counts_and_shapes(vits, tmp_path):
    sd = dict(vits.state_dict())
    for k in [k for k in sd if k.startswith("depth_head.scratch.refinenet2.")][:3]:
        del sd[k]
    del sd["depth_head.scratch.output_conv2.2.bias"]
    sd["depth_head.readout_projects.0.0.weight"] = torch.zeros(384, 768)
    sd["depth_head.projects.0.weight"] = torch.zeros(96, 384, 1, 1)
    sd["depth_head.projects.1.weight"] = torch.zeros(48, 384, 1, 1)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as info:
        load_depth_anything_v2(tmp_path / "bad.pth")
    message = str(info.value)
    assert "4 missing, 1 unexpected and 2 wrongly shaped key(s)" in message
    assert re.search(r"missing \(4\):\n    depth_head\.scratch\.refinenet2: 3 key\(s\)", message)
    assert "depth_head.scratch.output_conv2: 1 key(s), e.g. depth_head.scratch.output_conv2.2.bias" in message
    assert "unexpected (1):\n    depth_head.readout_projects.*: 1 key(s)" in message
    assert (
        "depth_head.projects.*: 2 key(s), depth_head.projects.0.weight expected (48, 384, 1, 1), found (96, 384, 1, 1)"
    ) in message


class _Payload:
    """Unpickling this runs ``exec(code)``: the shape of a malicious checkpoint."""

    def __init__(self, code):
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


def _touch(path):
    return _Payload(f"import pathlib; pathlib.Path({str(path)!r}).touch()")


def test_a_pickle_with_code_is_refused_and_its_code_does_not_run(tmp_path):
    proof = tmp_path / "proof_the_payload_works"
    pickle.loads(pickle.dumps(_touch(proof), protocol=2))  # an unsafe load would run it
    assert proof.exists()
    marker_raw, marker_zip = tmp_path / "pwned_raw", tmp_path / "pwned_zip"
    (tmp_path / "raw.pth").write_bytes(pickle.dumps(_touch(marker_raw), protocol=2))
    torch.save({"model": {"w": torch.zeros(1)}, "hook": _touch(marker_zip)}, tmp_path / "zip.pth")
    for name in ("raw.pth", "zip.pth"):
        with pytest.raises(
            CheckpointError,
            match=r"was refused: .*wants to call builtins\.exec, which can run any code.*Nothing in it was run",
        ):
            load_depth_anything_v2(tmp_path / name)
    assert not marker_raw.exists() and not marker_zip.exists()


def test_sha256_is_checked_before_the_file_is_parsed(files):
    path = files / "depth_anything_v2_vits.safetensors"
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert file_sha256(path) == digest
    assert load_depth_anything_v2(path, sha256=digest.upper()).encoder == "vits"
    with pytest.raises(CheckpointError, match=f"has sha256 {digest}, expected {'0' * 64}: the file differs"):
        load_depth_anything_v2(path, sha256="0" * 64)
    with pytest.raises(ValueError, match="sha256 must be 64 hexadecimal digits, got 'abc'"):
        load_depth_anything_v2(path, sha256="abc")


def test_unreadable_files_are_refused_with_their_reason(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist .*only read from local files"):
        load_depth_anything_v2(tmp_path / "missing.pth")
    (tmp_path / "w.onnx").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"must end in one of \('.pth', '.pt', '.bin', '.ckpt', '.safetensors'\)"):
        load_depth_anything_v2(tmp_path / "w.onnx")
    (tmp_path / "t.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="could not be read as a PyTorch checkpoint .*Unsupported operand"):
        load_depth_anything_v2(tmp_path / "t.pth")
    (tmp_path / "plain.pth").write_bytes(pickle.dumps({"a": 1}, protocol=2))
    with pytest.raises(CheckpointError, match="could not be read as a PyTorch checkpoint: Invalid magic number"):
        load_depth_anything_v2(tmp_path / "plain.pth")
    (tmp_path / "t.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage")
    with pytest.raises(CheckpointError, match="could not be read as safetensors"):
        load_depth_anything_v2(tmp_path / "t.safetensors")
    torch.save([torch.zeros(1)], tmp_path / "list.pth")
    with pytest.raises(CheckpointError, match="holds a list, not a state dict of tensors"):
        read_state_dict(tmp_path / "list.pth")
    torch.save({"epoch": 3, "w": torch.zeros(1)}, tmp_path / "mixed.pth")
    with pytest.raises(CheckpointError, match=r"non-tensor entries: \['epoch'\]"):
        read_state_dict(tmp_path / "mixed.pth")


def test_official_metric_file_names_give_the_range_and_warn_on_a_relative_load(vits, tmp_path):
    path = tmp_path / "depth_anything_v2_metric_hypersim_vits.pth"
    torch.save(vits.state_dict(), path)
    with pytest.warns(UserWarning, match=r"max_depth=20 is a guess from its name .*pass max_depth=20 to state it"):
        model = load_depth_anything_v2(path, kind="metric")
    assert model.max_depth == 20.0 and model.output_space == "depth"
    with pytest.warns(UserWarning, match="max_depth=80.0 differs from the 20 that its name"):
        assert load_depth_anything_v2(path, kind="metric", max_depth=80.0).max_depth == 80.0
    with pytest.warns(UserWarning, match="holds a metric model .*pass kind='metric' if the name is right"):
        load_depth_anything_v2(path)
    v1 = tmp_path / "depth_anything_vits14.pth"
    torch.save(vits.state_dict(), v1)
    with pytest.warns(UserWarning, match="named like a Depth Anything V1 checkpoint"):
        load_depth_anything_v2(v1)


def test_metric_without_a_range_is_refused(files):
    with pytest.raises(ValueError, match="kind='metric' needs max_depth"):
        load_depth_anything_v2(files / "depth_anything_v2_vits.pth", kind="metric")


def test_convert_writes_safetensors_with_metadata_that_the_loader_enforces(vits, files, tmp_path):
    src = files / "depth_anything_v2_vits.pth"
    dst = tmp_path / "vits_indoor.safetensors"
    meta = convert_checkpoint(src, dst, kind="metric", max_depth=20)
    assert meta["encoder"] == "vits" and meta["kind"] == "metric" and meta["max_depth"] == "20"
    assert meta["source_sha256"] == file_sha256(src)
    model = load_depth_anything_v2(dst, kind="metric")  # the range comes from the metadata
    assert model.max_depth == 20.0 and _same_weights(model, vits)
    with pytest.raises(CheckpointError, match="holds a metric model .*safetensors metadata.*pass kind='metric'"):
        load_depth_anything_v2(dst)
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind
    with pytest.raises(FileExistsError, match="exists; pass overwrite=True"):
        convert_checkpoint(src, dst)
    assert convert_checkpoint(src, dst, overwrite=True)["encoder"] == "vits"
    with pytest.raises(ValueError, match="must end in .safetensors"):
        convert_checkpoint(src, tmp_path / "x.pth")
    with pytest.raises(ValueError, match="is the source itself"):
        convert_checkpoint(dst, dst, overwrite=True)


def test_convert_refuses_a_checkpoint_that_does_not_fit_and_writes_nothing(vits, tmp_path):
    sd = dict(vits.state_dict())
    del sd["pretrained.norm.bias"]
    torch.save(sd, tmp_path / "broken.pth")
    with pytest.raises(CheckpointError, match="1 missing"):
        convert_checkpoint(tmp_path / "broken.pth", tmp_path / "out.safetensors")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.pth"]
