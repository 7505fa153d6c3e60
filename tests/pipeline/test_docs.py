"""The documentation's promises, read as text (no stage code is imported):

- every stage README is under 150 lines;
- every file a stage declares in OUTPUTS (stages/*/stage.py) is described in its section of
  docs/formats.md (the text from "## NN_name" to the next "## " heading);
- every link to docs/formats.md#anchor from the READMEs and from formats.md itself names a
  heading that exists (GitHub's anchor rule).
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FORMATS = ROOT / "docs" / "formats.md"
STAGES = sorted(p for p in (ROOT / "stages").glob("0*_*") if (p / "stage.py").is_file())
MAX_README_LINES = 150


def declared_outputs(stage_py: Path) -> list[str]:
    """The literal list assigned to OUTPUTS at module level of a stage.py."""
    tree = ast.parse(stage_py.read_text(), filename=str(stage_py))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "OUTPUTS" for t in node.targets):
            return list(ast.literal_eval(node.value))
    raise AssertionError(f"{stage_py} has no module-level OUTPUTS = [...] list literal")


def section(text: str, heading: str) -> str:
    """The text of the level-2 section whose heading starts with `heading`."""
    m = re.search(rf"^## {re.escape(heading)}\b.*?(?=^## |\Z)", text, flags=re.M | re.S)
    assert m, f"docs/formats.md has no '## {heading}' section"
    return m.group(0)


def anchors(markdown: str) -> set[str]:
    """GitHub's anchors of every heading: lower case, punctuation but '-' and '_' dropped,
    spaces to '-', repeats suffixed -1, -2, ..."""
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        if in_code or not re.match(r"#{1,6} ", line):
            continue
        slug = re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_there_are_stages():
    assert len(STAGES) >= 6, STAGES


@pytest.mark.parametrize("stage", STAGES, ids=lambda p: p.name)
def test_stage_readme_is_short(stage):
    n = len((stage / "README.md").read_text().splitlines())
    assert n < MAX_README_LINES, (f"{stage.name}/README.md has {n} lines (< {MAX_README_LINES}): "
                                  "move measurements to bench/results/<area>.md, formats to docs/formats.md")


@pytest.mark.parametrize("stage", STAGES, ids=lambda p: p.name)
def test_every_output_is_in_formats(stage):
    text = section(FORMATS.read_text(), stage.name)
    missing = [f for f in declared_outputs(stage / "stage.py") if f"`{f}" not in text]
    assert not missing, f"docs/formats.md's '## {stage.name}' section does not describe {missing}"


def test_formats_links_resolve():
    have = anchors(FORMATS.read_text())
    docs = [ROOT / "README.md", FORMATS, *(s / "README.md" for s in STAGES)]
    bad = []
    for doc in docs:
        text = doc.read_text()
        for target, anchor in re.findall(r"\]\(([^)#\s]*)#([^)\s]+)\)", text):
            if (doc == FORMATS and target == "") or target.endswith("formats.md"):
                if anchor not in have:
                    bad.append(f"{doc.relative_to(ROOT)}: #{anchor}")
    assert not bad, f"links to headings docs/formats.md lacks: {bad}"


def test_relative_links_exist():
    """Links from the READMEs and formats.md to other files of the checkout point at files that exist."""
    bad = []
    for doc in [ROOT / "README.md", FORMATS, *(s / "README.md" for s in STAGES)]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)\s]*)?\)", doc.read_text()):
            if "://" not in target and not (doc.parent / target).exists():
                bad.append(f"{doc.relative_to(ROOT)} -> {target}")
    assert not bad, f"links to missing files: {bad}"
