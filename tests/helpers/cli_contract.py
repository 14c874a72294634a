"""The command line's contract, as data: every command's flags, defaults, choices and help text.

``python tests/helpers/cli_contract.py`` writes it to ``tests/data/cli_contract.json``; ``test_cli_contract.py``
compares the parser against that file, so that moving where an option is declared (config metadata,
a shared helper) cannot silently rename a flag, change a default or drop a choice. Users' scripts
depend on all of them. Regenerate only for an intended change, and say so in the commit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

CONTRACT = Path(__file__).parents[1] / "data" / "cli_contract.json"


def _shown(value: Any) -> Any:
    """A value as ``--help`` shows it: defaults a preset supplies later are rendered by ``str`` there."""
    if isinstance(value, (list, tuple)):
        return [_shown(v) for v in value]
    return None if value is None else str(value)


def _action(action: argparse.Action) -> dict[str, Any]:
    return {
        "flags": list(action.option_strings),
        "dest": action.dest,
        "kind": type(action).__name__,
        "default": _shown(action.default),
        "choices": None if action.choices is None else [_shown(c) for c in action.choices],
        "nargs": _shown(action.nargs),
        "const": _shown(action.const),
        "required": action.required,
        "metavar": _shown(action.metavar),
        "type": getattr(action.type, "__name__", None if action.type is None else str(action.type)),
        "help": None if action.help is None else " ".join(str(action.help).split()),
    }


def cli_contract() -> dict[str, Any]:
    """``{command: {"actions": [...], "description": str, "help": str}}`` for every sub-command and the
    top level (``""``); ``help`` is the rendered ``--help`` at a fixed width of 100 columns."""
    from arthrosplat.cli import build_parser

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        return _contract(build_parser())
    finally:
        if columns is None:
            os.environ.pop("COLUMNS")
        else:
            os.environ["COLUMNS"] = columns


def _contract(parser: argparse.ArgumentParser) -> dict[str, Any]:
    commands: dict[str, Any] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                commands[name] = {
                    "description": " ".join((sub.description or "").split()),
                    "actions": [_action(a) for a in sub._actions],
                    "help": sub.format_help(),
                }
    commands[""] = {"description": " ".join((parser.description or "").split()),
                    "actions": [_action(a) for a in parser._actions if not isinstance(a, argparse._SubParsersAction)],
                    "help": parser.format_help()}
    return commands


if __name__ == "__main__":
    CONTRACT.parent.mkdir(exist_ok=True)
    CONTRACT.write_text(json.dumps(cli_contract(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {CONTRACT}", file=sys.stderr)
