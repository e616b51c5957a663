"""The documentation's links resolve, and the results page stays a page (issue 34)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.lstrip("#").strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {anchor(line) for line in path.read_text().splitlines() if line.startswith("#")}


def markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_every_relative_link_in_the_docs_reaches_a_file_and_its_heading():
    broken = []
    for page in markdown_files():
        for target in LINK.findall(page.read_text()):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file, _, fragment = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            if not dest.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_the_results_page_is_short_and_every_study_is_in_the_index():
    assert len((ROOT / "docs" / "results.md").read_text().splitlines()) <= 150
    studies = ROOT / "docs" / "studies"
    index = (studies / "README.md").read_text()
    files = sorted(p.name for p in studies.glob("[0-9][0-9]-*.md"))
    assert files and all(f"]({name})" in index for name in files)
    assert [name[:2] for name in files] == [f"{k:02d}" for k in range(len(files))]  # numbered without gaps


def test_the_anchor_rule_matches_github_s():
    assert anchor("## Folding (closed loop, the paper's Sec. VI)") == "folding-closed-loop-the-papers-sec-vi"
    assert anchor("## The ratio figure (Fig. 5)") == "the-ratio-figure-fig-5"
