"""Write the notebooks of this folder from the cell lists in `_cells*.py` and execute them.

    python notebooks/build_notebooks.py            # write + execute all (full size), in place
    JAXCTC_SMALL=1 python notebooks/build_notebooks.py 02   # small size, one notebook
    python notebooks/build_notebooks.py 06       # one notebook (06: _cells06.py, found by its name)

The committed notebooks are the executed full-size ones (outputs included).  Each notebook reads
JAXCTC_SMALL in its first code cell; the tests (tests/test_notebooks.py) execute them with
JAXCTC_SMALL=1.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time

import nbformat
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(HERE, f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def build(cells) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    for kind, src in cells:
        src = src.strip("\n")
        nb.cells.append(nbformat.v4.new_markdown_cell(src) if kind == "md" else nbformat.v4.new_code_cell(src))
    return nb


def execute(nb, timeout=900) -> float:
    t0 = time.perf_counter()
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": HERE}}).execute()
    return time.perf_counter() - t0


def main(argv):
    notebooks = dict(_load("_cells").NOTEBOOKS)
    for extra in sorted(f[:-3] for f in os.listdir(HERE) if f.startswith("_cells") and f.endswith(".py") and f != "_cells.py"):
        notebooks.update(_load(extra).NOTEBOOKS)  # _cells05.py, ...: one cells file per later notebook
    wanted = argv[1:] or None
    for name, cells in notebooks.items():
        if wanted and not any(name.startswith(w) for w in wanted):
            continue
        nb = build(cells)
        dt = execute(nb)
        path = os.path.join(HERE, f"{name}.ipynb")
        nbformat.write(nb, path)
        print(f"{name}: executed in {dt:.1f} s (JAXCTC_SMALL={os.environ.get('JAXCTC_SMALL', '')!r}) -> {path}")


if __name__ == "__main__":
    main(sys.argv)
