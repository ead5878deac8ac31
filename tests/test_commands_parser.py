"""The parser of ``oasis-dc fit | validate | test | predict`` (``lightning_app/commands/_parser.py``): config files."""

import pytest
from _configs import merged

from lightning_app.commands._args import CONFIG_DIR
from lightning_app.commands._parser import check_config_files
from lightning_app.commands.cli import main

DUPLICATE = """\
trainer:
  max_steps: 5
  log_every_n_steps: 1
  max_steps: 7
"""


def test_a_key_given_twice_is_refused_naming_the_file_the_key_and_both_lines(tmp_path):
    path = tmp_path / "twice.yaml"
    path.write_text(DUPLICATE)
    with pytest.raises(ValueError, match=r"twice\.yaml': the key 'max_steps' appears twice in one mapping \(lines 2 "
                       r"and 4\); expected each key once\."):  # fmt: skip
        check_config_files(["fit", "--config", str(path)])
    with pytest.raises(ValueError, match="appears twice"):
        check_config_files([f"--config={path}"])


def test_equal_keys_in_different_mappings_and_every_bundled_config_pass(tmp_path):
    path = tmp_path / "fine.yaml"
    path.write_text("model:\n  lr: 0.1\ntrainer:\n  lr: 0.1\n")
    check_config_files(["--config", str(path), "--config", "missing.yaml", "--config", "kitti_1shot"])
    check_config_files([a for p in sorted(CONFIG_DIR.glob("*.yaml")) for a in ("--config", str(p))])


@pytest.mark.parametrize("command", ["fit", "validate"])
def test_fit_and_validate_refuse_a_config_with_a_key_twice_in_one_line(tmp_path, capsys, command):
    path = tmp_path / "twice.yaml"
    path.write_text(DUPLICATE)
    assert main([command, "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"oasis-dc {command}: error: config {str(path)!r}: the key 'max_steps' appears twice")
    assert not (tmp_path / "lightning_logs").exists()


def test_fewshot_refuses_a_config_family_with_a_key_twice(tmp_path, capsys):
    for regime in ("1shot", "10shot", "100shot", "1seq"):
        (tmp_path / f"mine_{regime}.yaml").write_text(DUPLICATE)
    code = main(["fewshot", "--config", str(tmp_path / "mine"), "--shots", "1", "--seeds", "1",
                 "--out", str(tmp_path / "out")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "the key 'max_steps' appears twice in one mapping (lines 2 and 4)" in err and err.count("\n") == 1


def test_a_config_that_names_another_config_is_refused_with_the_repeated_config_options(tmp_path, capsys):
    base = CONFIG_DIR / "kitti_10shot.yaml"
    mine = tmp_path / "mine.yaml"
    mine.write_text(f"config: {base}\ntrainer:\n  max_steps: 5\n")  # jsonargparse would read the data section only
    with pytest.raises(ValueError, match=rf"names another config \(config: '{base}'\), which a subcommand merges only"):
        check_config_files(["--config", str(mine)])
    assert main(["fit", "--config", str(mine)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"give both instead: --config {base} --config {mine}" in err


def _parsed(args: list[str]) -> dict:
    from lightning_app.commands._quiet import quiet_lightning
    from lightning_app.commands.train import _OptionsCheck

    with quiet_lightning(None):
        cli = _OptionsCheck(args=args, run=False, check_paths=False, parser_kwargs={"exit_on_error": False})
    return cli.config.as_dict()


@pytest.mark.parametrize("family", ["kitti", "nyu", "synthetic_street", "synthetic_indoor"])
def test_a_bundled_regime_is_its_base_with_the_regimes_keys_over_it(tmp_path, family):
    import yaml

    base = yaml.safe_load((CONFIG_DIR / f"{family}.yaml").read_text())
    for regime in ("1shot", "10shot", "100shot", "1seq"):
        over = yaml.safe_load((CONFIG_DIR / f"{family}_{regime}.yaml").read_text())
        flat = tmp_path / f"{family}_{regime}.yaml"
        flat.write_text(yaml.safe_dump(merged(base, over)))
        composed = _parsed(["--config", f"{family}_{regime}"])
        assert str(composed.pop("config")[-1]).endswith(f"{family}_{regime}.yaml")
        expected = _parsed(["--config", str(flat)])
        expected.pop("config")
        assert composed == expected, regime
        assert composed["data"]["dataset"] == base["data"]["dataset"]


def test_a_regime_copied_without_its_base_is_refused_naming_the_base(tmp_path, capsys):
    mine = tmp_path / "mine_10shot.yaml"
    mine.write_text((CONFIG_DIR / "kitti_10shot.yaml").read_text())
    assert main(["fit", "--config", str(mine)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"config {str(mine)!r} extends 'kitti.yaml', which is not in its folder" in err
    (tmp_path / "kitti.yaml").write_text((CONFIG_DIR / "kitti.yaml").read_text())
    assert _parsed(["--config", str(mine)])["data"]["root"] == "data/kitti_depth"  # with its base beside it


@pytest.mark.parametrize(("text", "shown"), [("", "nothing (an empty file)"), ("- 1\n- 2\n", "a list")])
def test_an_empty_or_non_mapping_config_is_named(tmp_path, capsys, text, shown):
    path = tmp_path / "odd.yaml"
    path.write_text(text)
    assert main(["fit", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"config {str(path)!r} holds {shown}; expected a YAML mapping of options" in err


def test_configs_that_extend_each_other_in_a_loop_are_refused(tmp_path, capsys):
    (tmp_path / "a.yaml").write_text("# extends: b.yaml\ntrainer:\n  max_steps: 1\n")
    (tmp_path / "b.yaml").write_text("# extends: a.yaml\ntrainer:\n  max_steps: 2\n")
    assert main(["fit", "--config", str(tmp_path / "a.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "extends itself through" in err and "a.yaml" in err
