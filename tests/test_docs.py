"""Every Python example in docs/*.md runs."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md"))  # README.md: tests/test_readme.py
BLOCKS = [
    pytest.param(page, i, code, id=f"{page.name}-{i}")
    for page in PAGES
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), re.S))
]


@pytest.mark.parametrize(("page", "index", "code"), BLOCKS)
def test_example_runs(page, index, code):
    exec(compile(code, f"{page}:block{index}", "exec"), {"__name__": "__docs__"})
