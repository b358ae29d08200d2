"""The user documents hold together: the README stays a short guide, and every relative link in
README.md and docs/*.md reaches an existing file, and the heading its anchor names."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 250
"""The README is a user's guide; the rest goes to docs/ (issue 26)."""

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def without_code(text: str) -> str:
    """The text outside fenced code blocks and inline code spans (a link there is not one)."""
    return re.sub(r"`[^`\n]*`", "", FENCE.sub("", text))


def anchors(text: str) -> set[str]:
    """The anchors GitHub gives the headings of a markdown text: lower case, punctuation but
    '-' and '_' dropped, spaces to '-', a repeated one suffixed -1, -2, ..."""
    seen: dict[str, int] = {}
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", FENCE.sub("", text), re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.replace("`", "").lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        yield slug if count == 0 else f"{slug}-{count}"


def relative_links(path: Path) -> list[str]:
    return [target for target in LINK.findall(without_code(path.read_text()))
            if not re.match(r"[a-z][a-z0-9+.-]*:", target)]   # http:, https:, mailto: ...


def test_the_readme_is_at_most_250_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; move detail to docs/"


def test_the_anchor_rule_is_githubs():
    text = "# avic — a title\n## 5. Lifecycle: stepping by hand\n## `avic sim`: one process\n" \
           "## Update-rate bound γ (eq. 51)\n```\n# not a heading\n```\n## Notes\n## Notes\n"
    assert list(anchors(text)) == ["avic--a-title", "5-lifecycle-stepping-by-hand", "avic-sim-one-process",
                                   "update-rate-bound-γ-eq-51", "notes", "notes-1"]


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_reaches_a_file_and_its_heading(path):
    broken = []
    for target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        destination = (path.parent / file_part).resolve() if file_part else path
        if not destination.exists():
            broken.append(f"{target}: no such file")
        elif anchor and destination.suffix == ".md" and anchor not in set(anchors(destination.read_text())):
            broken.append(f"{target}: no heading with that anchor in {destination.relative_to(ROOT)}")
    assert not broken, broken


def test_the_link_check_sees_links_and_skips_code():
    text = "see [a](docs/a.md#b) and ![f](figures/x.png), [web](https://example.org)\n" \
           "`[not](a-link.md)`\n```\n[nor](this.md)\n```\n"
    found = [t for t in LINK.findall(without_code(text)) if not re.match(r"[a-z][a-z0-9+.-]*:", t)]
    assert found == ["docs/a.md#b", "figures/x.png"]
