"""The documentation site (mkdocs.yml, docs/): it builds without a warning, documents every public
name under its public path, and its code runs.

- `test_site_builds_strict`: ``mkdocs build --strict`` (a broken link, a missing anchor, a page
  left out of the nav, a docstring mkdocstrings cannot render: any warning fails; mkdocs.yml's
  ``validation:`` turns link and anchor problems into warnings).
- `test_site_shows_no_private_path`: no page of the built site names a private module
  (``jaxctc._...``).
- `test_every_public_name_documented`: every name of ``jaxctc.__all__``, ``jaxctc.models.__all__``,
  ``jaxctc.natural.__all__`` and ``jaxctc.plot.__all__`` has a docstring (as the site's griffe
  reads it) and an entry ``::: <public path>`` in the API reference (docs/api/*.md).
- `test_cli_reference_current`: docs/cli.md is what ``python docs/cli_reference.py`` writes from
  the argument parser.
- `test_code_blocks_run`: the code of the getting-started page and the how-to guides runs.

Code-block convention (docs/getting-started.md, docs/how-to/*.md): a fence with the info string
``python`` is run, the blocks of one page in order in one namespace (one page = one session;
every page starts by switching float64 on), each page in a fresh namespace; a block meant to be
read but not run (it needs several hosts, a GPU, a long run) is fenced ``py`` (highlighted the
same); shell commands are fenced ``text``.  Keep the run blocks tiny: JAXCTC_SMALL-sized grids,
a few tasks, a few steps.

The docs packages are part of the [test] extra: without them these tests fail (they do not skip),
unless JAXCTC_NO_DOCS_SITE=1 says that this environment has no docs packages on purpose.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# jaxctc._simulate, jaxctc.models._base (not jaxctc.__version__)
PRIVATE = re.compile(r"jaxctc(?:\.[A-Za-z]\w*)*\._(?!_)[A-Za-z_.]*")
RUN_PAGES = [DOCS / "getting-started.md", *sorted((DOCS / "how-to").glob("*.md"))]
PUBLIC_MODULES = ("jaxctc", "jaxctc.models", "jaxctc.natural", "jaxctc.plot")

pytestmark = pytest.mark.xdist_group("docs_site")


def _require_docs_packages() -> None:
    missing = [m for m in ("mkdocs", "material", "mkdocstrings_handlers.python", "mkdocs_jupyter", "griffe")
               if importlib.util.find_spec(m.split(".")[0]) is None
               or (m == "mkdocstrings_handlers.python" and importlib.util.find_spec(m) is None)]
    if not missing:
        return
    if os.environ.get("JAXCTC_NO_DOCS_SITE", "") not in ("", "0"):
        pytest.skip(f"JAXCTC_NO_DOCS_SITE is set and {missing} are not installed")
    pytest.fail(f"the documentation packages {missing} are missing: pip install -e '.[test]' (or '.[docs]')")


def build_site(site_dir: pathlib.Path, root: pathlib.Path = ROOT) -> subprocess.CompletedProcess:
    """``python -m mkdocs build --strict`` of the repository at `root` into `site_dir`."""
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site_dir)],
                          cwd=root, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> pathlib.Path:
    _require_docs_packages()
    out = tmp_path_factory.mktemp("site")
    proc = build_site(out)
    log = proc.stdout + proc.stderr
    warnings = [line for line in log.splitlines() if line.startswith(("WARNING", "ERROR"))]
    assert proc.returncode == 0 and not warnings, "mkdocs build --strict failed:\n" + ("\n".join(warnings) or log[-4000:])
    return out


def test_site_builds_strict(site):
    for page in ("index.html", "getting-started/index.html", "cli/index.html", "theory/index.html",
                 "performance/index.html", "faults/index.html", "calibration/index.html", "api/index.html",
                 "how-to/index.html", "tutorials/index.html"):
        assert (site / page).is_file(), page
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):  # every notebook is a tutorial page
        html = (site / "tutorials" / nb.stem / "index.html").read_text(encoding="utf-8")
        assert "jp-Cell" in html or "jp-Notebook" in html, nb.name
    api = (site / "api" / "closed-loop" / "index.html").read_text(encoding="utf-8")
    assert 'id="jaxctc.closed_loop"' in api and "Run a controller against a plant" in api


def test_site_shows_no_private_path(site):
    bad = {}
    for page in sorted(site.rglob("*.html")):
        found = sorted(set(PRIVATE.findall(page.read_text(encoding="utf-8"))))
        if found:
            bad[str(page.relative_to(site))] = found
    assert not bad, f"private module paths on the site: {bad}"


def _griffe_package():
    """jaxctc as the site's griffe reads it (the same extensions as mkdocs.yml)."""
    import griffe

    extensions = griffe.load_extensions(f"{DOCS / '_griffe_ext.py'}:NamespaceSubpackages",
                                        f"{DOCS / '_griffe_ext.py'}:HashColonComments")
    loader = griffe.GriffeLoader(search_paths=[str(ROOT)], extensions=extensions)
    pkg = loader.load("jaxctc")
    loader.resolve_aliases(external=False, implicit=False)
    return pkg


def test_every_public_name_documented():
    _require_docs_packages()
    import importlib

    pkg = _griffe_package()
    entries = set()
    for page in (DOCS / "api").glob("*.md"):
        entries |= set(re.findall(r"^::: ([\w.]+)\s*$", page.read_text(encoding="utf-8"), re.M))
    undocumented, unlisted = [], []
    for modname in PUBLIC_MODULES:
        mod = importlib.import_module(modname)
        for name in mod.__all__:
            path = f"{modname}.{name}"
            obj = getattr(mod, name)
            gobj = pkg[path.removeprefix("jaxctc.")]
            doc = gobj.docstring.value.strip() if gobj.docstring is not None else ""
            if not doc:
                undocumented.append(path)
            # listed under its own path, or (jaxctc.Example, jaxctc.Mechanism) the same object under
            # the public submodule that defines it
            same = [f"{sub}.{name}" for sub in PUBLIC_MODULES[1:]
                    if getattr(importlib.import_module(sub), name, None) is obj]
            if path not in entries and not any(s in entries for s in same):
                unlisted.append(path)
    assert not undocumented, f"public names without a docstring: {undocumented}"
    assert not unlisted, f"public names missing from docs/api/*.md ('::: NAME' entries): {unlisted}"


def test_cli_reference_current():
    sys.path.insert(0, str(DOCS))
    try:
        import cli_reference
    finally:
        sys.path.remove(str(DOCS))
    current = (DOCS / "cli.md").read_text(encoding="utf-8")
    assert current == cli_reference.render(), "docs/cli.md is out of date: run python docs/cli_reference.py"
    for name in ("demo", "evaluate", "models", "tune", "stability"):
        assert f"## jaxctc {name}\n" in current


def code_blocks(page: pathlib.Path) -> list[tuple[int, str]]:
    """(line, code) of every ```python block of a page (the blocks that run)."""
    blocks, lines = [], page.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)```(\S*)\s*$", lines[i])
        if m:
            indent, info, start = m.group(1), m.group(2), i + 1
            i += 1
            while i < len(lines) and lines[i].strip() != "```":
                i += 1
            if info == "python":
                blocks.append((start, textwrap.dedent("\n".join(l[len(indent):] for l in lines[start:i]))))
        i += 1
    return blocks


RUNNER = r"""
import json, sys, traceback
pages = json.loads(sys.stdin.read())
for page, blocks in pages:
    ns = {"__name__": "__docs__"}
    for line, code in blocks:
        try:
            exec(compile(code, f"{page}:{line}", "exec"), ns)
        except BaseException:
            print(f"FAILED {page}, block at line {line}:\n{traceback.format_exc()}", file=sys.stderr)
            sys.exit(1)
"""


def test_code_blocks_run(tmp_path):
    import json

    pages = [(str(p.relative_to(ROOT)), code_blocks(p)) for p in RUN_PAGES]
    assert sum(len(blocks) for _, blocks in pages) >= 10, "no runnable code found: the convention changed?"
    env = dict(os.environ, MPLBACKEND="Agg", JAXCTC_SMALL="1")
    proc = subprocess.run([sys.executable, "-c", RUNNER], input=json.dumps(pages), cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-5000:]
