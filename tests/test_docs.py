"""The README and docs/ point at files that exist, and stay short enough to read.

Every ``results/...`` path named in the README, in ``docs/``, in ``results/README.md`` and in the package
code must exist (braces and ``*`` are expanded; ``<placeholders>`` and f-string fields stand for any name), and every relative
markdown link must resolve, so that a figure's source cannot silently go missing when files move.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted((REPO / "docs").glob("*.md"))
PROSE = [REPO / "README.md", REPO / "results" / "README.md", REPO / "results" / "archive" / "README.md", *DOCS]
# the package (benchmarks name their default output files, which exist only once they have run)
CODE = sorted(p for d in ("lerobot_histat", "lerobot_policy_icrt_histat") for p in (REPO / d).rglob("*.py"))
RESULTS_PATH = re.compile(r"(?<![\w/.])results/[\w./{},*\-]*[\w*}/]")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _expand_braces(path: str) -> list[str]:
    parts = re.split(r"\{([^{}]*)\}", path)
    if len(parts) == 1:
        return [path]
    fixed, options = parts[0::2], [p.split(",") for p in parts[1::2]]
    return ["".join(x for pair in itertools.zip_longest(fixed, combo, fillvalue="") for x in pair)
            for combo in itertools.product(*options)]


def _exists(path: str, base: Path) -> bool:
    pattern = re.sub(r"\{[^{},]*\}", "*", path.rstrip("/"))  # an f-string field stands for any name
    return any(list(base.glob(p)) if "*" in p else (base / p).exists() for p in _expand_braces(pattern))


def _results_paths(files: list[Path]) -> list[tuple[str, str]]:
    found = []
    for f in files:
        text = re.sub(r"<[^<>\n]*>", "*", f.read_text())  # <placeholder> stands for any name
        for m in RESULTS_PATH.finditer(text):
            found.append((str(f.relative_to(REPO)), m.group(0).rstrip(".")))
    return found


@pytest.mark.parametrize("where", ["prose", "code"])
def test_every_results_path_named_exists(where):
    files = PROSE if where == "prose" else CODE
    missing = [(f, p) for f, p in _results_paths(files) if not _exists(p, REPO)]
    assert not missing, f"results/ paths that do not exist (moved? update the reference): {missing}"


def test_every_relative_link_resolves():
    broken = []
    for f in PROSE:
        for target in LINK.findall(f.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (f.parent / target).exists():
                broken.append((str(f.relative_to(REPO)), target))
    assert not broken, f"broken relative links: {broken}"


def test_readme_is_short_and_shows_install_command_and_results_first():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= 210, f"README.md has {len(lines)} lines; measurements belong in docs/ and results/"
    first_screen = "\n".join(lines[:60])
    for must in ("## Install", "make demo", "## Results at a glance"):
        assert must in first_screen, f"{must!r} is not on the README's first screen (60 lines)"


def test_readme_holds_no_measurement_log():
    text = (REPO / "README.md").read_text()
    for word in ("UTC", "this machine", "nothing else running"):
        assert word not in text, f"README.md says {word!r}: logs of how a figure was measured go to docs/"


def test_every_docs_page_is_linked_from_the_readme_or_another_page():
    linked = set()
    for f in PROSE:
        linked |= {(f.parent / t).resolve() for t in LINK.findall(f.read_text()) if "://" not in t}
    orphans = [p.name for p in DOCS if p.resolve() not in linked]
    assert not orphans, f"docs pages nobody links to: {orphans}"
