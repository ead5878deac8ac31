import subprocess
import sys

import cv2

from lightning_app.cli import main


def test_demo_fast_runs_end_to_end(capsys, tmp_path):
    assert main(["demo", "--fast", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "fast solver vs exact SciPy solve" in out
    for method in ("nearest-neighbour fill", "Laplace interpolation", "morphological fill", "aligned monocular map",
                   "Poisson prior (training-free)", "OASIS-DC 1-shot", "OASIS-DC 10-shot"):  # fmt: skip
        assert method in out and method in (tmp_path / "table.md").read_text()
    figure = cv2.imread(str(tmp_path / "figure.png"))
    assert figure.shape[1:] == (2 * 160, 3) and figure.shape[0] > 4 * 48  # 4 rows of panels and colour bars
    assert (tmp_path / "results.json").exists()


def test_help_and_unknown_command(capsys):
    assert main(["--help"]) == 0
    assert "demo" in capsys.readouterr().out
    proc = subprocess.run([sys.executable, "-m", "lightning_app.cli", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown command" in proc.stderr


def test_version_overview_and_typo_tip(capsys):
    from lightning_app.cli import _COMMANDS, main
    from oasis_modules import __version__

    assert main(["--version"]) == 0 and capsys.readouterr().out.strip() == f"oasis-dc {__version__}"
    assert main(["--help"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert all(any(line.strip().startswith(name + " ") for line in out) for name in _COMMANDS)  # one line each
    assert main(["fitt"]) == 2
    err = capsys.readouterr().err
    assert "did you mean `oasis-dc fit`?" in err and "oasis-dc fit --help" in err and len(err.splitlines()) == 1
