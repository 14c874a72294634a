"""Every command keeps its flags, defaults, choices and help (``tests/data/cli_contract.json``)."""

from __future__ import annotations

import json

import pytest

from helpers.cli_contract import CONTRACT, cli_contract

EXPECTED = json.loads(CONTRACT.read_text())
ACTUAL = cli_contract()


def test_the_same_commands_exist() -> None:
    assert sorted(ACTUAL) == sorted(EXPECTED)


@pytest.mark.parametrize("command", sorted(EXPECTED))
def test_a_command_keeps_every_flag_default_and_help(command: str) -> None:
    expected, actual = EXPECTED[command], ACTUAL.get(command)
    assert actual is not None, f"command {command!r} is gone"
    assert actual["description"] == expected["description"]
    by_dest = {(tuple(a["flags"]), a["dest"]): a for a in actual["actions"]}
    for want in expected["actions"]:
        key = (tuple(want["flags"]), want["dest"])
        assert key in by_dest, f"{command}: {want['flags'] or want['dest']} is gone"
        assert by_dest[key] == want, f"{command}: {want['flags'] or want['dest']} changed"
    assert [(tuple(a["flags"]), a["dest"]) for a in actual["actions"]] == [
        (tuple(a["flags"]), a["dest"]) for a in expected["actions"]
    ], f"{command}: flags added or reordered"
    assert actual["help"] == expected["help"], f"{command}: --help reads differently"
