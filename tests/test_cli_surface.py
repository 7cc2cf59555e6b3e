"""The command-line surface stays what users rely on.

Every command and subcommand of ``handle`` with its options (flags, positional
arguments, choices, whether required, how many values) is compared with the
snapshot in ``tests/data/cli_surface.json``. A change of the surface is then a
deliberate edit of that file, seen in review, never a side effect.
Regenerate after an intended change with
``HANDLE_WRITE_CLI_SNAPSHOT=1 python -m pytest tests/test_cli_surface.py``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from acq_console.main import build_parser

SNAPSHOT = Path(__file__).parent / "data" / "cli_surface.json"


def _option(action: argparse.Action) -> dict:
    kind = type(action).__name__.lstrip("_").replace("Action", "") or "Store"
    entry: dict = {"kind": kind, "dest": action.dest}
    if action.option_strings:
        entry["flags"] = sorted(action.option_strings)
    if action.required:
        entry["required"] = True
    if action.nargs not in (None, 0):
        entry["nargs"] = str(action.nargs)
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        entry["choices"] = sorted(str(c) for c in action.choices)
    return entry


def surface(parser: argparse.ArgumentParser, path: str = "handle") -> dict[str, list[dict]]:
    """Every command path of ``parser`` mapped to its options, subcommands walked."""
    table = {path: []}
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in sorted(action.choices.items()):
                table.update(surface(sub, f"{path} {name}"))
            continue
        table[path].append(_option(action))
    return table


def test_every_command_keeps_its_options():
    current = surface(build_parser())
    if os.environ.get("HANDLE_WRITE_CLI_SNAPSHOT"):
        SNAPSHOT.write_text(json.dumps(current, indent=1, sort_keys=True) + "\n")
    expected = json.loads(SNAPSHOT.read_text())
    assert sorted(current) == sorted(expected), "commands added or removed"
    for command in expected:
        assert current[command] == expected[command], f"options of '{command}' changed"


def test_the_surface_walk_sees_nested_commands_and_flags():
    table = surface(build_parser())
    assert "handle run start" in table and "handle grasp tasks train" in table
    flags = {f for o in table["handle run start"] for f in o.get("flags", [])}
    assert {"--name", "--at"} <= flags
