"""Every Python example in docs/**/*.md runs, and every relative link between the pages resolves."""

import pathlib
import re
import urllib.parse

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("**/*.md"))  # README.md: tests/test_readme.py
BLOCKS = [
    pytest.param(page, i, code, id=f"{page.relative_to(DOCS)}-{i}")
    for page in PAGES
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), re.S))
]
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")


@pytest.mark.parametrize(("page", "index", "code"), BLOCKS)
def test_example_runs(page, index, code):
    exec(compile(code, f"{page}:block{index}", "exec"), {"__name__": "__docs__"})


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped (``-`` and ``_`` kept), spaces to ``-``."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())  # a link in a heading keeps its text
    text = re.sub(r"[^\w\- ]", "", text.lower())
    return text.replace(" ", "-")


def anchors(page: pathlib.Path) -> set[str]:
    """The anchors of a page's headings, numbered ``-1``, ``-2``, ... where a slug repeats, as GitHub does."""
    seen: dict[str, int] = {}
    found = set()
    for line in FENCE.sub("", page.read_text()).splitlines():
        heading = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if heading:
            base = slug(heading.group(1))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return found


def links(page: pathlib.Path) -> list[str]:
    """The relative link targets of a page, outside code blocks and inline code."""
    text = INLINE_CODE.sub("", FENCE.sub("", page.read_text()))
    return [t for t in LINK.findall(text) if not re.match(r"[a-z][a-z0-9+.-]*:", t)]  # no http:, mailto:, ...


def test_slugs_follow_github():
    assert slug("Real time: sync-free, compiled, captured, mixed precision") == (
        "real-time-sync-free-compiled-captured-mixed-precision"
    )
    assert slug("Learnable core (`OASISDC`)") == "learnable-core-oasisdc"
    assert slug("The parameters: from the sensor's geometry and scan pattern") == (
        "the-parameters-from-the-sensors-geometry-and-scan-pattern"
    )
    assert slug("Sync-free path and torch.compile") == "sync-free-path-and-torchcompile"


def test_the_pages_have_links_to_check():
    assert sum(len(links(page)) for page in PAGES) > 20
    assert any(page.parent.name == "results" for page in PAGES)


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(DOCS)) for p in PAGES])
def test_every_relative_link_resolves(page):
    broken = []
    for target in links(page):
        path, _, fragment = urllib.parse.unquote(target).partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target}: no file {file.relative_to(ROOT) if file.is_relative_to(ROOT) else file}")
        elif fragment and file.suffix == ".md" and fragment not in anchors(file):
            broken.append(f"{target}: no heading with the anchor #{fragment} in {file.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)


DOC_REFERENCE = re.compile(r"\bdocs/((?:[\w-]+/)*[\w-]+\.md)(?:#([\w-]+))?")
SOURCES = [
    path
    for pattern in ("oasis_modules/**/*.py", "lightning_app/**/*.py", "lightning_app/configs/*.yaml", "benchmarks/*")
    for path in sorted(ROOT.glob(pattern))
    if path.is_file()
] + [ROOT / "README.md", ROOT / "Makefile"]


def test_the_code_names_only_pages_and_sections_that_exist():
    broken = []
    for source in SOURCES:
        for number, line in enumerate(source.read_text().splitlines(), 1):
            for page, fragment in DOC_REFERENCE.findall(line):
                file = DOCS / page
                if not file.exists():
                    broken.append(f"{source.relative_to(ROOT)}:{number}: docs/{page} does not exist")
                elif fragment and fragment not in anchors(file):
                    broken.append(f"{source.relative_to(ROOT)}:{number}: no #{fragment} in docs/{page}")
    assert not broken, "\n".join(broken)
