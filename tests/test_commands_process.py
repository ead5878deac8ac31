"""The command line's process set-up (``lightning_app/commands/_process.py``) and its one-line usage errors."""

import subprocess
import sys

import pytest
import torch

from lightning_app.commands._args import CommandParser
from lightning_app.commands._process import choose_threads, retain_memory_from_environment
from oasis_modules import allocator, retain_freed_memory


@pytest.mark.skipif(allocator._glibc() is None, reason="the setting exists on glibc only")
def test_the_command_line_retains_freed_memory_unless_told_not_to(monkeypatch):
    try:
        monkeypatch.setenv("OASIS_DC_MALLOC", "default")
        assert retain_memory_from_environment() is False
        monkeypatch.setenv("OASIS_DC_MALLOC", " Default ")
        assert retain_memory_from_environment() is False
        monkeypatch.delenv("OASIS_DC_MALLOC")
        assert retain_memory_from_environment() is True
    finally:
        assert retain_freed_memory(False)  # glibc's default values again for the rest of the suite


def test_one_thread_unless_omp_num_threads_says_otherwise(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        torch.set_num_threads(2)
        choose_threads()
        assert torch.get_num_threads() == 2
        monkeypatch.delenv("OMP_NUM_THREADS")
        choose_threads()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_usage_error_is_one_line_with_status_2(capsys):
    parser = CommandParser(prog="oasis-dc demo")
    parser.add_argument("--seeds", type=int)
    with pytest.raises(SystemExit) as exit_info:
        parser.parse_args(["--seeds", "two"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("oasis-dc demo: error: argument --seeds: invalid int value: 'two'")
    assert err.rstrip().endswith("(oasis-dc demo --help lists the options)")


def test_other_parsers_of_the_process_keep_argparse_behaviour():
    code = (
        "import argparse, lightning_app.commands.cli\n"
        "p = argparse.ArgumentParser(prog='mine')\n"
        "p.add_argument('--n', type=int)\n"
        "p.parse_args(['--n', 'x'])\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("usage: mine")  # argparse's own usage block: nothing was replaced process-wide
