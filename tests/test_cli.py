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
    assert figure.shape == (3 * 48, 2 * 160, 3)
    assert (tmp_path / "results.json").exists()


def test_help_and_unknown_command(capsys):
    assert main(["--help"]) == 0
    assert "demo" in capsys.readouterr().out
    proc = subprocess.run([sys.executable, "-m", "lightning_app.cli", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
