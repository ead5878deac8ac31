import subprocess
import sys

from lightning_app.cli import main


def test_demo_fast_prints_errors(capsys):
    assert main(["demo", "--fast"]) == 0
    out = capsys.readouterr().out
    assert "fast solver vs exact SciPy solve" in out
    assert "Poisson prior" in out and "aligned monocular map" in out


def test_help_and_unknown_command(capsys):
    assert main(["--help"]) == 0
    assert "demo" in capsys.readouterr().out
    proc = subprocess.run([sys.executable, "-m", "lightning_app.cli", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
