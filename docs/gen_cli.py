"""The command-line reference, generated from jaxchain's argparse parser.

Used two ways:

* as an MkDocs hook (``hooks: [docs/gen_cli.py]`` in mkdocs.yml): the marker
  ``<!-- cli-reference -->`` in docs/cli.md is replaced by the reference at
  every build, so the page cannot go stale;
* as a script, ``python docs/gen_cli.py``, printing the same Markdown.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

MARKER = "<!-- cli-reference -->"
WIDTH = "100"


def _parser() -> argparse.ArgumentParser:
    root = str(Path(__file__).resolve().parents[1])
    if root not in sys.path:  # the checkout's jaxchain, not an older installed copy
        sys.path.insert(0, root)
    os.environ["COLUMNS"] = WIDTH  # argparse wraps the help to the terminal width
    from jaxchain.cli import build_parser

    return build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _arguments_table(parser: argparse.ArgumentParser) -> list[str]:
    rows = ["| argument | meaning | default |", "| --- | --- | --- |"]
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.option_strings:
            names = ", ".join(f"`{s}`" for s in action.option_strings)
            if action.nargs != 0:
                metavar = action.metavar or action.dest.upper()
                names += f" `{' '.join(metavar) if isinstance(metavar, tuple) else metavar}`"
        else:
            names = f"`{action.metavar or action.dest}`"
        helptext = action.help or ""
        if "%(" in helptext:
            helptext = helptext % {**vars(action), "prog": parser.prog}
        if action.choices and not isinstance(action, argparse._SubParsersAction):
            helptext += f" (one of: {', '.join(map(str, action.choices))})"
        default = ""
        if action.required:
            default = "required"
        elif action.default not in (None, False, argparse.SUPPRESS) and action.nargs != 0:
            default = f"`{action.default}`"
        rows.append(f"| {names} | {_cell(helptext)} | {default} |")
    return rows


def cli_reference() -> str:
    """Markdown: the top-level usage, then each subcommand's usage, description and arguments."""
    parser = _parser()
    out = ["```text", parser.format_usage().strip(), "```", "", "| option | meaning |", "| --- | --- |",
           "| `--version` | print the version (`jaxchain.__version__`, the version in pyproject.toml) and exit |",
           "| `-h`, `--help` | help on the command or, after a subcommand, on the subcommand |", ""]
    for name, sub in _subcommands(parser).items():
        out += [f"## `jaxchain {name}`", "", "```text", sub.format_usage().strip(), "```", ""]
        if sub.description:
            if isinstance(sub.formatter_class, type) and issubclass(sub.formatter_class,
                                                                   argparse.RawDescriptionHelpFormatter):
                out += ["```text", sub.description.strip("\n"), "```", ""]
            else:
                out += [" ".join(sub.description.split()), ""]
        out += _arguments_table(sub) + [""]
    return "\n".join(out)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """MkDocs hook: fill the marker of docs/cli.md."""
    if MARKER in markdown:
        return markdown.replace(MARKER, cli_reference())
    return markdown


if __name__ == "__main__":
    print(cli_reference())
