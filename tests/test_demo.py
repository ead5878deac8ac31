import builtins
import contextlib
import io
import json
import re

import cv2
import numpy as np
import pytest

from lightning_app.commands import demo
from lightning_app.figures import MISSING_BGR, colorize_depth
from oasis_modules.synthetic import SyntheticDepthCompletion

H, W = 48, 160  # the --fast scenes


@pytest.fixture(scope="module")
def fast_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    flushes = []

    def spy(*args, **kwargs):
        flushes.append(kwargs.get("flush", False))
        builtins.print(*args, **kwargs)

    buffer = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(buffer):
        mp.setattr(demo, "print", spy, raising=False)
        assert demo.main(["--fast", "--out", str(out)]) == 0
    return out, buffer.getvalue(), flushes


def _depth_map():
    depth = np.tile(np.linspace(5.0, 80.0, W, dtype=np.float32), (H, 1))
    depth[:10] = 0.0  # no value: above the top beam
    depth[20, 20] = np.nan
    return depth


def test_colorize_depth_stacks_a_colour_bar_in_metres_under_the_map():
    depth = _depth_map()
    preview = colorize_depth(depth, 80.0)
    assert preview.dtype == np.uint8 and preview.shape[1] == W and preview.shape[0] > H + 20
    assert np.array_equal(preview[:H], colorize_depth(depth, 80.0, colorbar=False))
    assert colorize_depth(depth, 80.0, colorbar=False).shape == (H, W, 3)
    legend = preview[H:]
    bar_row = max(legend, key=lambda row: len(np.unique(row, axis=0)))  # the colour bar: a row of many colours
    assert len(np.unique(bar_row, axis=0)) > 50
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_TURBO)[0]
    assert (bar_row[10] == turbo[-20:]).all(axis=1).any()  # near (red, turbo's top) at the left end


def test_missing_pixels_are_neutral_grey_not_black():
    preview = colorize_depth(_depth_map(), 80.0, colorbar=False)
    assert tuple(preview[0, 0]) == MISSING_BGR != (0, 0, 0) and tuple(preview[20, 20]) == MISSING_BGR
    for colormap in (cv2.COLORMAP_TURBO, cv2.COLORMAP_INFERNO):  # the depth and the error colours never give it
        lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], colormap)[0].astype(int)
        assert np.abs(lut - np.array(MISSING_BGR)).max(axis=1).min() > 20
    assert tuple(colorize_depth(np.full((4, 4), 80.0), 80.0, colorbar=False)[0, 0]) != MISSING_BGR


def test_demo_figure_has_a_ground_truth_panel_rmse_titles_and_colour_bars(fast_run):
    out, text, _ = fast_run
    figure = cv2.imread(str(out / "figure.png"))
    assert figure.shape[1] == 2 * W and figure.shape[0] > 4 * H  # 4 rows of 2 panels, then the colour bars
    titles = text.split("figure, frame")[1].splitlines()[0].split(" | ")
    assert len(titles) == 8 and "ground truth (simulated)" in titles
    gt = SyntheticDepthCompletion("street", "test", 2, height=H, width=W, seed=0)[0]["gt"][0].numpy()
    grey = (figure == MISSING_BGR).all(axis=2)
    below_title = np.arange(H)[:, None] >= 24  # the titles' anti-aliased text has greys too
    gt_grey, prior_grey = grey[H : 2 * H, W : 2 * W], grey[2 * H : 3 * H, :W]  # row 2 right, row 3 left
    assert np.array_equal(gt_grey & below_title, (gt <= 0) & below_title) and (gt_grey & (gt <= 0)).sum() > 100
    assert not (prior_grey & below_title).any()  # the prior is dense
    for name in ("Poisson prior", "OASIS-DC 1-shot", "OASIS-DC 10-shot"):
        assert re.search(rf"{name}: RMSE \d+\.\d{{3}} m", text), name


def test_demo_prints_numbered_phase_lines_and_flushes_them(fast_run):
    _, text, flushes = fast_run
    phases = re.findall(r"^\[(\d+)/(\d+) \d+ s\] ", text, flags=re.M)
    assert len(phases) == 5 and phases[-1] == ("5", "5")
    assert "fine-tuning OASIS-DC on 1 frame(s)" in text and "scoring 7 methods" in text
    assert flushes and all(flushes)
    report = re.search(r"solver's own report: relative residual (\S+) \(tolerance (\S+)\), converged$", text, re.M)
    assert report and float(report.group(1)) <= float(report.group(2)) == 1e-6


def test_demo_table_says_why_one_shot_can_trail_the_prior(fast_run):
    out, text, _ = fast_run
    table = (out / "table.md").read_text()
    assert demo.one_shot_note() in table and demo.one_shot_note() in text
    assert "1-shot can trail the prior" in table and "RECIPE_TRAIN_RESIDUAL" in table
    assert "no spread" in table and "±" not in table.split("\n\n")[1]


def test_demo_seeds_give_mean_and_std(tmp_path, capsys):
    assert demo.main(["--fast", "--seeds", "0", "1", "--out", str(tmp_path)]) == 0
    assert "[8/8 " in capsys.readouterr().out  # 1 + 3 per seed + 1 phases
    table = (tmp_path / "table.md").read_text()
    assert re.search(r"\| OASIS-DC 10-shot \| \d+\.\d{3} ± \d+\.\d{3} \|", table)
    assert "sample std over seeds 0, 1" in table
    row = json.loads((tmp_path / "results.json").read_text())["OASIS-DC 1-shot"]
    assert row["seeds"] == [0, 1] and len(row["rmse_m_per_seed"]) == 2
    assert row["rmse_m"] == pytest.approx(np.mean(row["rmse_m_per_seed"]))
    assert row["rmse_m_std"] == pytest.approx(np.std(row["rmse_m_per_seed"], ddof=1))
    with pytest.raises(SystemExit):
        demo.main(["--fast", "--seed", "0", "--seeds", "1", "2", "--out", str(tmp_path)])


def test_demo_fine_tuning_prints_a_flushed_step_counter(fast_run):
    _, text, flushes = fast_run
    assert flushes and all(flushes)  # the counter's lines are flushed as the phase lines
    for total in (10, 20):  # --fast: 10 steps at 1 shot, 20 at 10 shots; a line every 10 % of them
        steps = [int(k) for k in re.findall(rf"^ +step (\d+)/{total} \(\d+ %\), \d+ s$", text, flags=re.M)]
        assert steps == list(range(total // 10, total + 1, total // 10)), text


def test_demo_output_is_free_of_the_trainers_chatter(tmp_path):
    """The phases and the step counter only: no accelerator lines, no litlogger tip, no stop notice.

    In a subprocess: pytest's log capture would hide Lightning's log lines from the test either way.
    """
    import os
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [sys.executable, "-m", "lightning_app.commands.cli", "demo", "--fast", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    out, err = run.stdout, run.stderr
    assert run.returncode == 0, err
    assert "step 10/10 (100 %)" in out
    for noise in ("GPU available", "TPU available", "litlogger", "`Trainer.fit` stopped", "LeafSpec"):
        assert noise not in out + err, noise


def test_step_counter_prints_every_tenth_and_stops_with_its_block():
    import torch

    lines = []
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    with demo._StepCounter(600, lines.append).counting():
        for _ in range(600):
            optimizer.step()
    assert [line.split()[1] for line in lines] == [f"{k}/600" for k in range(60, 601, 60)]
    assert lines[-1].startswith("      step 600/600 (100 %), ")
    optimizer.step()  # the hook is gone with the block
    assert len(lines) == 10
    short = []
    with demo._StepCounter(3, short.append).counting():
        for _ in range(5):  # more steps than announced: no line past the total
            optimizer.step()
    assert [line.split()[1] for line in short] == ["1/3", "2/3", "3/3"]


def test_demo_out_must_be_a_folder(tmp_path, capsys):
    from lightning_app.commands.cli import main

    (tmp_path / "r.npy").write_bytes(b"x")
    assert main(["demo", "--fast", "--out", str(tmp_path / "r.npy")]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.startswith("oasis-dc demo: error: --out: expected a folder") and "got the file" in err
    assert "Errno" not in err
