"""Write docs/cli.md, the command-line reference, from the argparse parser itself
(`jaxctc._cli.build_parser()`), so the page lists every subcommand and option as the program
parses them.  Run ``python docs/cli_reference.py`` after changing the command line;
tests/test_docs_site.py fails while docs/cli.md differs from what this script writes."""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "cli.md"

INTRO = """\
# The command line

`jaxctc` is installed with the package (`pip install .`). Every subcommand prints its options
with `jaxctc COMMAND --help`; this page lists the same options, generated from the program's
argument parser (`python docs/cli_reference.py` writes it; a test checks that it is current).

Conventions shared by the subcommands:

- exit code 0 on success, 1 for a failed run (a solver error, out of memory, or a batch in which
  every task failed), 2 for every usage error (an unknown model or task, a bad value, an
  unwritable or occupied output folder), with one line `jaxctc COMMAND: error: ...` on stderr;
- the program switches JAX's float64 mode on (`JAXCTC_DISABLE_X64=1` asks for float32) and turns
  on JAX's persistent compilation cache in `~/.cache/jaxctc/jax` (or `$JAXCTC_CACHE_DIR`;
  `JAXCTC_NO_CACHE=1` turns it off), so a second run of the same command skips most compilation;
- plots are written as PNG files (matplotlib's Agg backend unless `MPLBACKEND` is set).

How-to guides that use it: [batch evaluation](how-to/batch.md), [your own
mechanism](how-to/own-mechanism.md), [several devices and hosts](how-to/devices-and-hosts.md),
[tuning gains](how-to/tuning.md), [stability charts](how-to/stability.md).
"""


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _options(parser: argparse.ArgumentParser) -> list[str]:
    fmt = parser._get_formatter()
    rows = ["| option | meaning |", "|---|---|"]
    for action in parser._actions:
        if isinstance(action, (argparse._SubParsersAction,)) or action.help == argparse.SUPPRESS:
            continue
        invocation = fmt._format_action_invocation(action)
        meaning = fmt._expand_help(action) if action.help else ""
        if action.required:
            meaning = f"**required**; {meaning}"
        rows.append(f"| `{_cell(invocation)}` | {_cell(meaning)} |")
    return rows


def render() -> str:
    os.environ["COLUMNS"] = "80"  # argparse wraps the usage lines at the terminal's width
    from jaxctc._cli import build_parser

    parser = build_parser()
    parser.prog = "jaxctc"
    lines = [INTRO, "## jaxctc", "", "```text", parser.format_usage().strip(), "```", ""]
    lines += _options(parser) + [""]
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        lines += [f"## jaxctc {name}", "", _cell(sp.description or ""), "", "```text",
                  sp.format_usage().strip(), "```", ""]
        lines += _options(sp) + [""]
        if sp.epilog:  # e.g. the per-model defaults the options' "below" refers to
            lines += ["```text", sp.epilog.strip(), "```", ""]
    return "\n".join(lines).rstrip() + "\n"


def main() -> int:
    OUT.write_text(render(), encoding="utf-8")
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
