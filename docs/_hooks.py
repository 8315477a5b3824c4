"""MkDocs hook (``hooks:`` in mkdocs.yml): pages whose sources live outside docs/.

- ``notebooks/*.ipynb`` (executed and committed; rebuilt by ``python notebooks/build_notebooks.py``)
  become ``tutorials/<name>.ipynb``, rendered by mkdocs-jupyter with ``execute: false``;
- ``bench/RESULTS.md`` (written by ``python -m bench``) becomes ``performance.md``.

The files are added in ``on_files`` before mkdocs-jupyter's own ``on_files`` (which wraps every
``*.ipynb`` file as a page) runs, hence the higher priority; every notebook is appended to the
"Tutorials" section of the nav (``on_config``), and ``<!-- notebooks -->`` in a page becomes
their list.  ``mkdocs serve`` watches them too.
"""

from __future__ import annotations

import os
import pathlib
import re

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = pathlib.Path(__file__).resolve().parents[1]


def external_pages() -> dict[str, pathlib.Path]:
    """{site path of the page: its source file outside docs/}."""
    pages = {f"tutorials/{p.name}": p for p in sorted((ROOT / "notebooks").glob("*.ipynb"))}
    pages["performance.md"] = ROOT / "bench" / "RESULTS.md"
    return pages


def _notebook_title(path: pathlib.Path) -> str:
    """The first markdown heading of a notebook, else its file name."""
    import json

    for cell in json.loads(path.read_text(encoding="utf-8")).get("cells", []):
        if cell.get("cell_type") == "markdown":
            for line in "".join(cell.get("source", "")).splitlines():
                if line.startswith("#"):
                    return line.lstrip("#").strip()
    return path.stem


def on_config(config):
    """No ``.ruff_cache`` in the repository (mkdocstrings formats signatures with ruff).

    Every notebook goes into the "Tutorials" section of the nav, in file-name order, after the
    entries written in mkdocs.yml (a notebook added later needs no change there)."""
    os.environ.setdefault("RUFF_NO_CACHE", "true")
    for entry in config.nav or []:
        if isinstance(entry, dict) and "Tutorials" in entry:
            section = entry["Tutorials"]
            listed = {v if isinstance(v, str) else next(iter(v.values())) for v in section}
            for uri in external_pages():
                if uri.startswith("tutorials/") and uri not in listed:
                    section.append(uri)
    return config


def on_page_markdown(markdown, page, config, files):
    """``<!-- notebooks -->`` in a page becomes the list of the tutorial notebooks."""
    if "<!-- notebooks -->" not in markdown:
        return markdown
    items = [f"- [{_notebook_title(path)}]({pathlib.PurePosixPath(uri).name})"
             for uri, path in external_pages().items() if uri.startswith("tutorials/")]
    return markdown.replace("<!-- notebooks -->", "\n".join(items))


@event_priority(100)
def on_files(files, config):
    for uri, path in external_pages().items():
        if path.is_file():
            files.append(File.generated(config, uri, abs_src_path=str(path)))
    return files


def on_nav(nav, config, files):
    """mkdocs-jupyter's `NotebookFile` wrapper reads ``abs_src_path`` through mkdocs' default
    (docs_dir + src_uri), not the path a generated file was given: set it again on the wrappers
    (``on_nav`` runs after every plugin's ``on_files``)."""
    pages = external_pages()
    for f in files:
        path = pages.get(f.src_uri)
        if path is not None and f.abs_src_path != str(path):
            f.__dict__["abs_src_path"] = str(path)
    return nav


_PRIVATE_TITLE = re.compile(r' title="[^"]*jaxctc(?:\.[A-Za-z]\w*)*\._(?!_)[^"]*"')


def on_post_page(output, page, config):
    """Drop the tooltips mkdocstrings puts on type names with their defining module's path
    (``<span title="jaxctc._simulate.Array">``): the site shows only public paths."""
    return _PRIVATE_TITLE.sub("", output)


def on_serve(server, config, builder):
    for path in external_pages().values():
        server.watch(str(path))
    return server
