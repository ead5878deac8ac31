import subprocess
import sys

import cv2
import pytest

from lightning_app.commands.cli import main


def test_demo_fast_runs_end_to_end(capsys, tmp_path):
    assert main(["demo", "--fast", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "solver's own report: relative residual" in out
    for method in ("nearest-neighbour fill", "Laplace interpolation", "morphological fill", "aligned monocular map",
                   "Poisson prior (training-free)", "OASIS-DC 1-shot", "OASIS-DC 10-shot"):  # fmt: skip
        assert method in out and method in (tmp_path / "table.md").read_text()
    figure = cv2.imread(str(tmp_path / "figure.png"))
    assert figure.shape[1:] == (2 * 160, 3) and figure.shape[0] > 4 * 48  # 4 rows of panels and colour bars
    assert (tmp_path / "results.json").exists()


def test_help_and_unknown_command(capsys):
    assert main(["--help"]) == 0
    assert "demo" in capsys.readouterr().out
    proc = subprocess.run([sys.executable, "-m", "lightning_app.commands.cli", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown command" in proc.stderr


def test_version_overview_and_typo_tip(capsys):
    from lightning_app.commands.cli import _COMMANDS, main
    from oasis_modules import __version__

    assert main(["--version"]) == 0 and capsys.readouterr().out.strip() == f"oasis-dc {__version__}"
    assert main(["--help"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert all(any(line.strip().startswith(name + " ") for line in out) for name in _COMMANDS)  # one line each
    assert main(["fitt"]) == 2
    err = capsys.readouterr().err
    assert "did you mean `oasis-dc fit`?" in err and "oasis-dc fit --help" in err and len(err.splitlines()) == 1


# ---------------------------------------------------------------- issue 14: help speed, extras, threads


def _python(code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (nothing imported yet), from the repository root."""
    import os
    from pathlib import Path

    full_env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"} | (env or {})
    root = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full_env, cwd=root)


_RUN_MAIN = """
import sys
{before}
from lightning_app.commands.cli import main
try:
    code = main({argv!r})
except SystemExit as exit_:
    code = exit_.code
print("exit", code, "torch imported:", "torch" in sys.modules, flush=True)
{after}
"""


_LIGHT_COMMANDS = ("complete", "evaluate", "fewshot", "demo", "convert-weights", "precompute-mde")


@pytest.mark.parametrize("argv", [["--version"], *([c, "--help"] for c in _LIGHT_COMMANDS)], ids=" ".join)
def test_help_and_version_do_not_import_torch(argv):
    proc = _python(_RUN_MAIN.format(before="", argv=argv, after=""))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "exit 0 torch imported: False", proc.stdout[-2000:]
    if argv == ["--help"] or argv[-1] == "--help":
        assert "usage: oasis-dc" in proc.stdout


def test_version_comes_from_the_installed_metadata_and_falls_back_to_the_source(monkeypatch):
    import importlib.metadata

    from lightning_app.commands import cli
    from oasis_modules import __version__

    assert cli._version() == importlib.metadata.version("oasis-dc") == __version__

    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", missing)
    assert cli._version() == __version__


def test_a_missing_extra_is_one_line_naming_it_and_exit_2(tmp_path):
    (tmp_path / "nyu.mat").write_bytes(b"")  # never opened: h5py is missing first
    argv = ["fit", "--config", "nyu_1shot", f"--data.root={tmp_path / 'nyu.mat'}", f"--data.relative={tmp_path}",
            "--data.dataset_args={split_file: null, num_samples: 500}",
            f"--trainer.default_root_dir={tmp_path}"]  # fmt: skip
    proc = _python(_RUN_MAIN.format(before="sys.modules['h5py'] = None  # as if not installed", argv=argv, after=""))
    err = [line for line in proc.stderr.splitlines() if "error" in line.lower()]  # Lightning logs its set-up too
    assert proc.stdout.splitlines()[-1].startswith("exit 2 "), proc.stdout[-2000:] + proc.stderr[-3000:]
    assert len(err) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert err[0] == proc.stderr.strip().splitlines()[-1] and err[0].startswith("oasis-dc fit: error: ")
    assert "pip install 'oasis-dc[nyu]'" in err[0] and "h5py" in err[0]


def test_only_an_import_error_that_names_an_extra_is_a_user_error(monkeypatch, capsys):
    from lightning_app.commands import cli
    from oasis_modules.mde import MissingDependencyError

    def extra(argv):
        raise MissingDependencyError("reading X needs h5py, in the 'nyu' extra: pip install 'oasis-dc[nyu]'")

    def bug(argv):
        raise ImportError("cannot import name 'foo' from 'oasis_modules'")

    monkeypatch.setitem(cli._COMMANDS, "complete", (extra, ""))
    assert cli.main(["complete"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    monkeypatch.setitem(cli._COMMANDS, "complete", (bug, ""))
    with pytest.raises(ImportError, match="cannot import name"):  # a bug keeps its traceback
        cli.main(["complete"])


@pytest.mark.parametrize(("omp", "threads"), [(None, 1), ("2", 2)])
def test_one_torch_thread_unless_omp_num_threads_says_otherwise(omp, threads):
    after = "import torch; print('threads', torch.get_num_threads())"
    env = {} if omp is None else {"OMP_NUM_THREADS": omp}
    proc = _python(_RUN_MAIN.format(before="", argv=["complete"], after=after), env=env)  # exits 2: no options
    assert proc.stdout.splitlines()[-2].startswith("exit 2 "), proc.stdout + proc.stderr[-2000:]
    assert proc.stdout.splitlines()[-1] == f"threads {threads}"


def test_help_shows_the_defaults(capsys):
    def help_of(command):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        return " ".join(capsys.readouterr().out.split())

    complete = help_of("complete")
    assert "largest depth in metres (default: 80.0)" in complete
    assert "NYU 1000) (default: 256.0)" in complete and "(default: None)" not in complete
    evaluate = help_of("evaluate")
    assert "(default: outputs/evaluate)" in evaluate and "(default: None)" not in evaluate
    assert "(default: 80.0)" in evaluate
    assert "output folder (created) (default: outputs/demo)" in help_of("demo")
    assert "--input-size" in help_of("precompute-mde")


# ---------------------------------------------------------------- second audit: set-up errors, warnings, option names


def test_a_missing_dependency_error_is_a_set_up_error_without_string_matching(monkeypatch, capsys):
    from lightning_app.commands import cli
    from oasis_modules.mde import MissingDependencyError

    def missing(argv):
        raise MissingDependencyError("this needs foo: pip install foo")  # names no extra: the class alone decides

    monkeypatch.setitem(cli._COMMANDS, "complete", (missing, ""))
    assert cli.main(["complete"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == "oasis-dc complete: error: this needs foo: pip install foo (--debug shows the traceback)"
    with pytest.raises(MissingDependencyError):
        cli.main(["complete", "--debug"])


def test_a_warning_prints_as_one_clean_line_and_the_handler_is_restored(monkeypatch, capsys):
    import warnings

    from lightning_app.commands import cli

    def warns(argv):
        message = "'x.pth' holds a metric model, but kind='relative' was asked; pass kind='metric'"
        warnings.warn(message, UserWarning, stacklevel=1)
        return 0

    before = warnings.showwarning
    monkeypatch.setitem(cli._COMMANDS, "complete", (warns, ""))
    assert cli.main(["complete"]) == 0
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert (
        line
        == "oasis-dc complete: warning: 'x.pth' holds a metric model, but --kind relative was asked; pass --kind metric"
    )
    assert warnings.showwarning is before


def test_cli_names_writes_the_loader_arguments_as_options():
    from lightning_app.commands._args import cli_names

    text = "max_depth applies to kind='metric' only; kind='relative' got max_depth=5.0."
    assert (
        cli_names(text, "convert-weights")
        == "--max-depth applies to --kind metric only; --kind relative got --max-depth 5.0."
    )
    text = "pass encoder='vits', or encoder=None to detect it; (its name ('hypersim' models use max_depth=20))"
    assert cli_names(text, "precompute-mde") == (
        "pass --encoder vits, or omit --encoder to detect it; (its name ('hypersim' models use --max-depth 20))"
    )
    assert cli_names("kind='metric'", "fit") == "kind='metric'"  # a command without these options: unchanged


# ---------------------------------------------------------------- third audit: Lightning's refusals, a full disk


def test_lightning_misconfiguration_is_a_user_error_in_one_line(monkeypatch, capsys):
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from lightning_app.commands import cli

    def refused(argv):
        raise MisconfigurationException("`max_steps` must be a non-negative integer or -1. You passed -5.")

    monkeypatch.setitem(cli._COMMANDS, "fit", (refused, ""))
    assert cli.main(["fit"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("oasis-dc fit: error: --trainer.max_steps must be") and "-5" in line, line


def test_fit_with_a_negative_max_steps_is_one_line_exit_2(tmp_path):
    argv = ["fit", "--config", "synthetic_street_1shot", "--trainer.max_steps=-5",
            f"--trainer.default_root_dir={tmp_path}"]  # fmt: skip
    proc = _python(_RUN_MAIN.format(before="", argv=argv, after=""))
    assert proc.stdout.splitlines()[-1].startswith("exit 2 "), proc.stdout[-2000:] + proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert "Traceback" not in proc.stderr and last.startswith("oasis-dc fit: error: "), proc.stderr[-3000:]
    assert "--trainer.max_steps" in last and "-5" in last, last


@pytest.mark.parametrize("code", ["ENOSPC", "EDQUOT"])
def test_a_full_disk_is_a_user_error_in_one_line(monkeypatch, capsys, code):
    import errno

    from lightning_app.commands import cli

    def full(argv):
        raise OSError(getattr(errno, code), "could not save the checkpoint 'last.ckpt': No space left on device")

    monkeypatch.setitem(cli._COMMANDS, "fit", (full, ""))
    assert cli.main(["fit"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("oasis-dc fit: error: ") and "could not save the checkpoint" in line


def test_other_exceptions_keep_their_traceback(monkeypatch):
    import errno

    from lightning_app.commands import cli

    def bug(argv):
        raise OSError(errno.EIO, "input/output error")

    monkeypatch.setitem(cli._COMMANDS, "fit", (bug, ""))
    with pytest.raises(OSError, match="input/output"):
        cli.main(["fit"])
    monkeypatch.setitem(cli._COMMANDS, "fit", (lambda argv: 1 / 0, ""))
    with pytest.raises(ZeroDivisionError):
        cli.main(["fit"])
