"""Few-shot subsets: seeded, repeatable across runs, 70/30 for model selection, kept in list files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_data_kitti import write_kitti_tree

from oasis_modules.data import KITTIDepthCompletion, fewshot_subset, one_sequence_subset, read_subset_list

HERE = Path(__file__).resolve().parent


class Keys(torch.utils.data.Dataset):
    """A dataset that is only keys (and sequences), in a chosen order."""

    def __init__(self, keys, split=None):
        self.keys = list(keys)
        self.sequences = [k.split("/")[0] for k in self.keys]
        if split is not None:
            self.split = split

    def __len__(self):
        return len(self.keys)

    def __getitem__(self, i):
        return self.keys[i]


KEYS = [f"drive_{d:02d}/{f:04d}" for d in range(8) for f in range(60)]  # 480 frames in 8 sequences


@pytest.mark.parametrize(("shots", "n_train", "n_val"), [(1, 1, 0), (2, 1, 1), (10, 7, 3), (100, 70, 30)])
def test_sizes_and_the_70_30_split(shots, n_train, n_val):
    split = fewshot_subset(Keys(KEYS), shots, seed=0)
    assert len(split.train) == len(split.train_keys) == n_train and len(split.val_keys) == n_val
    assert (split.val is None) == (n_val == 0)
    assert not set(split.train_keys) & set(split.val_keys)
    assert [split.train.dataset[i] for i in split.train.indices] == list(split.train_keys)
    if split.val is not None:
        assert [split.val[i] for i in range(len(split.val))] == list(split.val_keys)
    assert split.meta == {"kind": "fewshot", "shots": str(shots), "seed": "0", "dataset": "Keys", "frames": "480"}


def test_same_seed_same_subset_and_different_seeds_differ():
    draws = {seed: fewshot_subset(Keys(KEYS), 10, seed) for seed in range(5)}
    again = fewshot_subset(Keys(KEYS), 10, 3)
    assert again.train_keys == draws[3].train_keys and again.val_keys == draws[3].val_keys
    subsets = {d.train_keys + d.val_keys for d in draws.values()}
    assert len(subsets) == 5
    assert len({fewshot_subset(Keys(KEYS), 1, s).train_keys for s in range(20)}) > 15


def test_subset_does_not_depend_on_listing_order():
    shuffled = [KEYS[i] for i in torch.randperm(len(KEYS), generator=torch.Generator().manual_seed(9))]
    a, b = fewshot_subset(Keys(KEYS), 100, 7), fewshot_subset(Keys(shuffled), 100, 7)
    assert a.train_keys == b.train_keys and a.val_keys == b.val_keys
    assert [b.train.dataset[i] for i in b.train.indices] == list(b.train_keys)


def test_identical_in_a_fresh_process(tmp_path):
    """Another run (another interpreter, another hash seed) draws the same subset."""
    code = (
        "import json; from oasis_modules.data import fewshot_subset, one_sequence_subset;"
        "keys = [f'drive_{d:02d}/{f:04d}' for d in range(8) for f in range(60)];"
        "seqs = [k.split('/')[0] for k in keys];"
        "Keys = type('Keys', (), {'keys': keys, 'sequences': seqs, '__len__': lambda self: len(keys)});"
        "a = fewshot_subset(Keys(), 10, 42); b = one_sequence_subset(Keys(), seed=5);"
        "print(json.dumps([a.train_keys, a.val_keys, b.meta['sequence'], b.val_keys]))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "123"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True, cwd=HERE.parent
    )
    a, b = fewshot_subset(Keys(KEYS), 10, 42), one_sequence_subset(Keys(KEYS), seed=5)
    assert json.loads(out.stdout) == [list(a.train_keys), list(a.val_keys), b.meta["sequence"], list(b.val_keys)]


def test_list_file_round_trip_and_reuse(tmp_path):
    path = tmp_path / "lists" / "kitti_10shot_seed3.txt"
    drawn = fewshot_subset(Keys(KEYS), 10, 3, list_file=path)
    assert path.is_file() and [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    listed = read_subset_list(path)
    assert listed["train"] == list(drawn.train_keys) and listed["val"] == list(drawn.val_keys)
    assert listed["meta"]["shots"] == "10" and listed["meta"]["seed"] == "3"
    # the file wins over a new draw: an edited file is what the next run trains on
    new = next(k for k in KEYS if k not in drawn.train_keys + drawn.val_keys)
    path.write_text(path.read_text().replace(drawn.train_keys[0], new))
    again = fewshot_subset(Keys(KEYS), 10, 3, list_file=path)
    assert new in again.train_keys and drawn.train_keys[0] not in again.train_keys
    with pytest.raises(ValueError, match=r"was drawn with seed=3, but seed=4 was asked for"):
        fewshot_subset(Keys(KEYS), 10, 4, list_file=path)
    with pytest.raises(ValueError, match=r"was drawn with shots=10, but shots=100 was asked for"):
        fewshot_subset(Keys(KEYS), 100, 3, list_file=path)
    with pytest.raises(ValueError, match=r"key\(s\) of subset list .* are not in the dataset"):
        fewshot_subset(Keys(KEYS[:50]), 10, 3, list_file=path)
    path.write_text("# oasis-dc subset list v1\ntrain\n")
    with pytest.raises(ValueError, match=r"line 2: expected 'train <key>' or 'val <key>'"):
        read_subset_list(path)
    path.write_text("a list\n")
    with pytest.raises(ValueError, match="is not an oasis-dc subset list"):
        fewshot_subset(Keys(KEYS), 10, 3, list_file=path)


def test_one_sequence_subset():
    split = one_sequence_subset(Keys(KEYS), "drive_03", seed=1)
    assert len(split.train_keys) == 42 and len(split.val_keys) == 18
    assert {k.split("/")[0] for k in split.train_keys + split.val_keys} == {"drive_03"}
    assert sorted(split.train_keys + split.val_keys) == [k for k in KEYS if k.startswith("drive_03/")]
    drawn = {one_sequence_subset(Keys(KEYS), seed=s).meta["sequence"] for s in range(12)}
    assert (
        len(drawn) > 3 and one_sequence_subset(Keys(KEYS), seed=4).meta == one_sequence_subset(Keys(KEYS), seed=4).meta
    )
    with pytest.raises(ValueError, match=r"sequence 'drive_99' is not in the dataset \(8 sequences: 'drive_00'"):
        one_sequence_subset(Keys(KEYS), "drive_99")


def test_one_sequence_list_file(tmp_path):
    path = tmp_path / "seq.txt"
    a = one_sequence_subset(Keys(KEYS), seed=2, list_file=path)
    b = one_sequence_subset(Keys(KEYS), a.meta["sequence"], seed=2, list_file=path)
    assert a.train_keys == b.train_keys and read_subset_list(path)["meta"]["kind"] == "sequence"
    other = "drive_00" if a.meta["sequence"] != "drive_00" else "drive_01"
    with pytest.raises(ValueError, match=rf"was drawn with sequence={a.meta['sequence']}, but sequence={other}"):
        one_sequence_subset(Keys(KEYS), other, seed=2, list_file=path)
    with pytest.raises(ValueError, match="was drawn with kind=sequence, but kind=fewshot"):
        fewshot_subset(Keys(KEYS), 10, 2, list_file=path)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"shots must be an integer in 1..480"):
        fewshot_subset(Keys(KEYS), 481, 0)
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*32\)"):
        fewshot_subset(Keys(KEYS), 10, 2**32)
    with pytest.raises(ValueError, match="val_fraction must be in"):
        fewshot_subset(Keys(KEYS), 10, 0, val_fraction=1.0)
    with pytest.raises(ValueError, match="drawn from the training split only, got a dataset of split='val'"):
        fewshot_subset(Keys(KEYS, split="val"), 10, 0)
    with pytest.raises(TypeError, match="dataset must have `keys`"):
        fewshot_subset(torch.utils.data.TensorDataset(torch.zeros(5)), 1, 0)


def test_on_a_kitti_tree(tmp_path):
    root = write_kitti_tree(
        tmp_path / "kitti", drives={"2011_09_26_drive_0001_sync": 6, "2011_09_26_drive_0002_sync": 4}
    )
    train = KITTIDepthCompletion(root, "train", crop_size=(16, 48))
    split = fewshot_subset(train, 10, seed=0, list_file=tmp_path / "subset.txt")
    assert len(split.train) == 7 and len(split.val) == 3
    sample = split.train[0]
    assert sample["key"] == split.train_keys[0] and sample["image"].shape == (3, 16, 48)
    seq = one_sequence_subset(train, "2011_09_26_drive_0002_sync")
    assert len(seq.train) + len(seq.val) == 8  # 4 frames x 2 cameras
    write_kitti_tree(tmp_path / "kitti", split="val", drives={"2011_09_26_drive_0003_sync": 2})
    with pytest.raises(ValueError, match="training split only"):
        fewshot_subset(KITTIDepthCompletion(root, "val"), 1, seed=0)


def test_fewshot_table_says_n_a_for_one_seed_and_resume_is_keyed_on_overrides(tmp_path, monkeypatch, capsys):
    import lightning_app.commands.fewshot as fewshot

    one = [{"regime": "1shot", "seed": "1", "test/rmse_mm": "1500", "overrides": ""}]
    assert "± n/a" in fewshot.summarize(one) and "± 0.0" not in fewshot.summarize(one)
    calls = []

    def fake_run(config, regime, seed, out, overrides):
        calls.append((regime, seed, tuple(overrides)))
        return {"regime": regime, "seed": str(seed), "overrides": " ".join(overrides), "test/rmse_mm": "1000"}

    monkeypatch.setattr(fewshot, "_run_one", fake_run)
    monkeypatch.setattr(fewshot, "_config_for", lambda prefix, regime: Path("x.yaml"))
    monkeypatch.setattr(fewshot, "_check_overrides", lambda configs, overrides: None)
    args = ["--config", "synthetic_street", "--seeds", "1", "--shots", "1", "--out", str(tmp_path)]
    assert fewshot.fewshot_main(args) == 0 and len(calls) == 1
    assert fewshot.fewshot_main(args) == 0 and len(calls) == 1  # resumed: same overrides, nothing to run
    with pytest.raises(ValueError, match=r"--out .* holds runs made with other overrides"):
        fewshot.fewshot_main([*args, "--model.lr=0.1"])  # other overrides would silently keep the old rows


# --------------------------------------------------------------------------------------- pass-through options
def _fewshot_without_runs(monkeypatch):
    """``lightning_app.commands.fewshot`` whose runs are recorded instead of trained (the option checks stay real)."""
    import lightning_app.commands.fewshot as fewshot

    calls = []

    def fake_run(config, regime, seed, out, overrides):
        calls.append(list(overrides))
        return {"regime": regime, "seed": str(seed), "test/rmse_mm": "1000"}

    monkeypatch.setattr(fewshot, "_run_one", fake_run)
    return fewshot, calls


@pytest.mark.parametrize(
    ("option", "named"),
    [
        ("--trainer.max_stepz=2", "did you mean --trainer.max_steps?"),
        ("--model.schedule=linear", "'onecycle', 'cosine', 'constant'"),
        ("--data.dataset_args={hieght: 3}", "did you mean 'height'?"),
    ],
)
def test_fewshot_checks_the_pass_through_options_before_the_first_run(tmp_path, monkeypatch, capsys, option, named):
    from lightning_app.commands.cli import main

    _, calls = _fewshot_without_runs(monkeypatch)
    argv = ["fewshot", "--config", "synthetic_street", "--seeds", "0", "--shots", "1", "10", "--out", str(tmp_path),
            "--trainer.max_steps", "2", option]  # fmt: skip
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("oasis-dc fewshot: error: pass-through option "), err
    assert option in lines[0] and named in lines[0] and "`oasis-dc fit --help`" in lines[0]
    assert "usage:" not in err and "[fewshot]" not in out and not calls  # before the first run
    assert not (tmp_path / "results.csv").exists()


def test_fewshot_refuses_a_stray_value_and_the_options_that_print_and_exit(tmp_path, monkeypatch, capsys):
    from lightning_app.commands.cli import main

    _, calls = _fewshot_without_runs(monkeypatch)
    base = ["fewshot", "--config", "synthetic_street", "--seeds", "0", "--shots", "1", "--out", str(tmp_path)]
    for extra, named in ((["--sequence", "stray"], "unrecognised argument 'stray'"),
                         (["--print_config"], "--print_config does not pass through"),
                         (["--model.model.help", "OASISDC"], "--model.model.help does not pass through")):  # fmt: skip
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and named in err[0], err
    assert not calls


def test_fewshot_takes_the_space_form_and_resumes_whatever_the_order(tmp_path, monkeypatch, capsys):
    from lightning_app.commands.cli import main

    fewshot, calls = _fewshot_without_runs(monkeypatch)
    base = ["fewshot", "--config", "synthetic_street", "--seeds", "0", "--shots", "1", "--out", str(tmp_path)]
    # the README's form: --data.root /data/kitti (a value after a space), beside --key=value
    assert main([*base, "--data.root", "/data/kitti", "--trainer.max_steps=2", "--model.lr", "0.001"]) == 0
    assert calls == [["--data.root=/data/kitti", "--trainer.max_steps=2", "--model.lr=0.001"]]
    capsys.readouterr()
    # the same overrides in another order and form: resumed, nothing runs
    assert main([*base, "--model.lr=0.001", "--trainer.max_steps", "2", "--data.root=/data/kitti"]) == 0
    assert len(calls) == 1 and "done already, skipped" in capsys.readouterr().out
    # other overrides: refused, naming --out
    assert main([*base, "--model.lr=0.002", "--trainer.max_steps=2", "--data.root=/data/kitti"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "holds runs made with other overrides" in err and len(calls) == 1


def test_normalised_overrides_and_their_order_free_key():
    from lightning_app.commands.fewshot import normalise_overrides, overrides_key

    assert normalise_overrides(["--data.root", "/d", "--model.lr", "-1e-3", "--x=1", "--data.relative"]) == [
        "--data.root=/d", "--model.lr=-1e-3", "--x=1", "--data.relative"]  # fmt: skip
    a = ["--trainer.max_steps=9", "--model.lr=1", "--data.root=/d"]
    assert overrides_key(a) == overrides_key(a[::-1]) == "--data.root=/d --model.lr=1 --trainer.max_steps=9"
    # the order of options on one key, or on a key and one inside it, is what fit gets: it stays
    assert overrides_key(["--model.lr=2", "--model.lr=1"]) != overrides_key(["--model.lr=1", "--model.lr=2"])
    nested = ["--data.dataset_args={size: 3}", "--data.dataset_args.height=48"]
    assert overrides_key(nested) != overrides_key(nested[::-1])
    assert overrides_key([*nested, "--model.lr=1"]) == overrides_key(["--model.lr=1", *nested])


def test_fewshot_help_imports_neither_torch_nor_lightning():
    code = (
        "import sys\n"
        "from lightning_app.commands.fewshot import build_parser\n"
        "text = ' '.join(build_parser().format_help().split())\n"
        "assert 'pass through' in text and 'oasis-dc fit --help' in text, text\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lightning', 'jsonargparse'))\n"
        "assert not heavy, heavy\n"
    )
    env = {**os.environ, "PYTHONPATH": str(HERE.parent)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--data.root", "{missing}"], "--data.root '{missing}' does not exist; expected the KITTI depth root"),
        (["--data.root", "{folder}", "--data.relative", "rel"], "--data.relative 'rel' does not exist"),
    ],
)
def test_fewshot_refuses_a_missing_data_path_before_any_run_folder(tmp_path, monkeypatch, capsys, extra, named):
    from lightning_app.commands.cli import main

    _, calls = _fewshot_without_runs(monkeypatch)
    monkeypatch.chdir(tmp_path)
    places = {"missing": str(tmp_path / "no_kitti"), "folder": str(tmp_path)}
    out = tmp_path / "outputs" / "fewshot"
    argv = ["fewshot", "--config", "kitti", "--seeds", "1", "--shots", "1", "--out", str(out),
            *[e.format(**places) for e in extra]]  # fmt: skip
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"oasis-dc fewshot: error: {named.format(**places)}"), lines
    assert "regime 1shot" in lines[0] and not calls
    assert not out.exists() and not list(tmp_path.rglob("lightning_logs"))  # no <out>/1shot/seed1/lightning_logs


def test_a_fewshot_run_checks_its_data_paths_before_its_trainer(tmp_path, monkeypatch):
    import lightning_app.commands.fewshot as fewshot

    monkeypatch.chdir(tmp_path)  # the run itself, without the protocol's up-front check: still no version_N
    config = fewshot._config_for("kitti", "1shot")
    with pytest.raises(FileNotFoundError, match=r"^--data\.root '/nonexistent/kitti' does not exist"):
        fewshot._run_one(config, "1shot", 1, tmp_path / "out", ["--data.root=/nonexistent/kitti"])
    assert not list(tmp_path.rglob("lightning_logs")) and not (tmp_path / "out" / "1shot").exists()


@pytest.mark.parametrize(("seed", "named"), [("-1", "got -1"), (str(2**32), f"got {2**32}"), ("1.5", "'1.5'")])
def test_fewshot_checks_the_seeds_at_parse_time_and_creates_nothing(tmp_path, monkeypatch, capsys, seed, named):
    from lightning_app.commands.cli import main

    _, calls = _fewshot_without_runs(monkeypatch)
    out = tmp_path / "X"
    with pytest.raises(SystemExit) as exit_info:
        main(["fewshot", "--config", "synthetic_street", "--seeds", "0", seed, "--out", str(out)])
    std_out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert exit_info.value.code == 2 and len(lines) == 1 and "--seeds" in lines[0] and named in lines[0], err
    assert "[fewshot]" not in std_out and not calls and not out.exists()
