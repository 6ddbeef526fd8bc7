"""Citations into docs/DESIGN.md point at sections that exist, and no citation points outside the repository."""

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "DESIGN.md"
#: folders that are not the project's own text (environments, data, runs, build output)
SKIP_DIRS = {".git", ".venv", "datasets", "runs", "build", "__pycache__", ".pytest_cache", ".hypothesis", "out"}
SUFFIXES = {".py", ".md", ".sh", ".toml", ".txt", ".cfg", ".json"}
#: written split so that this file does not cite anything itself
CITATION = re.compile(r"DESIGN" + r"\.md §\s*([0-9]+)")
OLD_CITATION = re.compile(r"\bDESIGN" + r" §")
OUTSIDE = ("PLATFORM" + ".md", "../shared/" + "DESIGN")


def _text_files():
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        for name in files:
            path = Path(folder) / name
            if path.suffix in SUFFIXES or name == "run":
                try:
                    yield path, path.read_text(encoding="utf-8")
                except (UnicodeDecodeError, OSError):
                    continue


def _sections() -> set[str]:
    return set(re.findall(r"^## §([0-9]+) ", DESIGN.read_text(encoding="utf-8"), flags=re.MULTILINE))


def test_design_sections_are_numbered_in_order():
    numbers = [int(n) for n in re.findall(r"^## §([0-9]+) ", DESIGN.read_text(encoding="utf-8"), flags=re.MULTILINE)]
    assert numbers == list(range(1, len(numbers) + 1)), numbers


def test_every_cited_design_section_exists():
    sections = _sections()
    cited, missing = 0, []
    for path, text in _text_files():
        for match in CITATION.finditer(text):
            cited += 1
            if match.group(1) not in sections:
                line = text.count("\n", 0, match.start()) + 1
                missing.append(f"{path.relative_to(ROOT)}:{line}: §{match.group(1)}")
    assert cited > 0, "no citation found: the scan is broken"
    assert not missing, f"cited sections missing from docs/DESIGN.md (it has §{sorted(sections, key=int)}): {missing}"


def test_no_citation_points_outside_the_repository():
    bad = []
    for path, text in _text_files():
        for lineno, line in enumerate(text.splitlines(), 1):
            if OLD_CITATION.search(line) or any(s in line for s in OUTSIDE):
                bad.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()[:100]}")
    assert not bad, "cite docs/DESIGN.md §N, or state the fact in place: " + "; ".join(bad)
