"""The repository stands on its own: the theory the code cites is in docs/theory.md."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _texts(*globs):
    for g in globs:
        for p in ROOT.glob(g):
            yield p, p.read_text(encoding="utf-8")


def test_no_reference_to_internal_notes():
    """No code, notebook or README points to documents that are not in the repository."""
    for p, text in _texts("jaxctc/**/*.py", "notebooks/*.py", "notebooks/*.ipynb", "README.md", "docs/*.md"):
        assert "DESIGN" not in text, p
        assert "seed/000_" not in text, p


def test_every_cited_equation_is_in_the_theory():
    """Every equation number (3.x) cited in the package appears in docs/theory.md."""
    theory = (ROOT / "docs" / "theory.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"\(3\.(\d+)\)", theory))
    cited = set()
    for _, text in _texts("jaxctc/**/*.py"):
        cited |= set(re.findall(r"\(3\.(\d+)\)", text))
        for a, b in re.findall(r"\(3\.(\d+)\)-\(3\.(\d+)\)", text):
            cited |= {str(i) for i in range(int(a), int(b) + 1)}
    assert cited, "no equation cited?"
    missing = sorted(cited - documented, key=int)
    assert not missing, f"cited in jaxctc but not in docs/theory.md: {['(3.%s)' % m for m in missing]}"
    for section in ("4A", "4B", "4C", "4D"):
        assert "## 4" in theory and section in theory
