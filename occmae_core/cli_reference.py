"""``docs/cli.md`` written from the ``occmae`` parser itself, so that the reference cannot drift from the code:
``python -m occmae_core.cli_reference > docs/cli.md``; ``tests/test_docs.py`` fails when the file differs."""
from __future__ import annotations

import argparse

from occmae_core.cli import build_parser

HEADER = """# `occmae` command reference

Generated from the command's own parser (`python -m occmae_core.cli_reference > docs/cli.md`); a test fails when
this page and the code differ. `occmae COMMAND --help` prints the same text. Every JSON file a command writes also
holds `checkpoint`, `sources`, `frames`, `threshold`, `preset` and `occmae_version`: enough to repeat the run.
"""


def _rows(parser: argparse.ArgumentParser) -> list[str]:
    out = ["| argument | default | what it does |", "|---|---|---|"]
    for a in parser._actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        name = ", ".join(f"`{s}`" for s in a.option_strings) or f"`{a.dest}`"
        if a.nargs in ("+", "*"):
            name += " ..."
        default = "" if a.default in (None, False, argparse.SUPPRESS) or not a.option_strings else f"`{a.default}`"
        choices = f" (choices: {', '.join(map(str, a.choices))})" if a.choices else ""
        text = (a.help or "").replace("|", "\\|").replace("\n", " ")
        out.append(f"| {name} | {default} | {text}{choices} |")
    return out


def _commands(parser: argparse.ArgumentParser, prefix: str) -> list[str]:
    lines = []
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        helps = {c.dest: c.help for c in action._choices_actions}
        for name, sub in action.choices.items():
            title = f"{prefix} {name}"
            lines += [f"## `{title}`", "", helps.get(name) or "", ""]
            if sub.description:
                lines += [" ".join(sub.description.split()), ""]
            if any(not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) for a in sub._actions):
                lines += _rows(sub) + [""]
            lines += _commands(sub, title)
    return lines


def reference() -> str:
    """The whole page."""
    parser = build_parser()
    return "\n".join([HEADER, *_rows(parser), "", *_commands(parser, "occmae")]).rstrip() + "\n"


if __name__ == "__main__":
    print(reference(), end="")
