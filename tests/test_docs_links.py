"""README.md and docs/ link only to files inside the repository (users get the repository alone)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
#: links to the software the project builds on are fine; paths outside the repository are not
EXTERNAL_OK = ("https://github.com/NVIDIA/warp",)


def _pages():
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_link_resolves_inside_the_repository():
    bad = []
    for page in _pages():
        for target in LINK.findall(page.read_text()):
            if target.startswith(("http://", "https://")):
                if not target.startswith(EXTERNAL_OK):
                    bad.append(f"{page.name}: {target}")
                continue
            path = (page.parent / target).resolve()
            if ROOT not in path.parents or not path.exists():
                bad.append(f"{page.name}: {target}")
    assert not bad, bad


def test_no_page_sends_the_reader_to_the_shared_folder():
    for page in _pages():
        text = page.read_text()
        assert "../shared" not in text and "shared folder" not in text and "CONVENTIONS.md" not in text, page.name
