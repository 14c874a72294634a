"""Options declared on config fields (``arthrosplat.options``): flags, defaults, booleans, presets."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import pytest

from arthrosplat.errors import ArthrosplatError
from arthrosplat.options import ConfigError, Default, add_config_arguments, config_from_args, flag, given


@dataclass(frozen=True)
class Example:
    steps: int = field(default=10, metadata=flag("--steps", "steps (default: %(default)s)", metavar="N"))
    mode: str = field(default="a", metadata=flag("--mode", "mode", choices=("a", "b")))
    limit: float | None = field(default=None, metadata=flag("--limit", "limit", unit="mm"))
    flat: bool = field(default=True, metadata=flag("--flat", "flat", negative="--no-flat", negative_help="not flat"))
    keep: bool = field(default=True, metadata=flag("--no-keep", "drop", dest="keep"))
    loud: bool = field(default=False, metadata=flag("--loud", "loud"))
    hidden: int = 3

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ConfigError(f"--steps must be >= 0, got {self.steps}")


def parser_for(**options) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, Example, **options)
    return parser


def test_every_flagged_field_becomes_its_option_with_type_choices_and_default() -> None:
    parser = parser_for()
    by_flag = {a.option_strings[0]: a for a in parser._actions if a.option_strings and a.dest != "help"}
    assert list(by_flag) == ["--steps", "--mode", "--limit", "--flat", "--no-flat", "--no-keep", "--loud"]
    assert by_flag["--steps"].type is int and by_flag["--steps"].metavar == "N" and by_flag["--steps"].default == 10
    assert by_flag["--mode"].choices == ("a", "b")
    assert by_flag["--limit"].type is float
    assert "steps (default: 10)" in parser.format_help()


def test_parsed_options_build_the_config_and_booleans_go_both_ways() -> None:
    parser = parser_for()
    assert config_from_args(Example, parser.parse_args([])) == Example()
    conf = config_from_args(Example, parser.parse_args(["--steps", "4", "--mode", "b", "--limit", "2.5",
                                                        "--no-flat", "--no-keep", "--loud"]))
    assert conf == Example(steps=4, mode="b", limit=2.5, flat=False, keep=False, loud=True, hidden=3)
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "c"])


def test_lazy_defaults_keep_the_base_values_unless_given() -> None:
    parser = parser_for(lazy=True)
    args = parser.parse_args(["--loud"])
    assert isinstance(args.steps, Default) and str(args.steps) == "10" and given(args.steps) is None
    preset = Example(steps=99, mode="b")
    assert config_from_args(Example, args, base=preset) == Example(steps=99, mode="b", loud=True)
    assert config_from_args(Example, parser.parse_args(["--steps", "10"]), base=preset).steps == 10


def test_only_the_named_fields_in_that_order() -> None:
    parser = parser_for(names=("loud", "steps"))
    assert [a.dest for a in parser._actions[1:]] == ["loud", "steps"]
    with pytest.raises(ValueError, match="hidden"):
        parser_for(names=("hidden",))


def test_a_bad_value_is_a_value_error_for_callers_and_a_user_error_for_the_cli() -> None:
    with pytest.raises(ValueError, match="--steps"):
        Example(steps=-1)
    with pytest.raises(ArthrosplatError):
        config_from_args(Example, parser_for().parse_args(["--steps", "-2"]))


@dataclass(frozen=True)
class WithInput:
    source: str = field(metadata=flag("source", "what to read", metavar="SRC"))
    camera: str = field(metadata=flag("--camera", "its camera", metavar="FILE"))
    rate: float | None = field(default=None, metadata=flag("--rate", "rate", type=lambda text: abs(float(text))))
    model: str = field(
        default="m",
        metadata=flag("--model", "weights", variants={"pipeline": {"name": "--w", "dest": "w", "help": "w"}}),
    )


def test_positional_and_required_fields_a_value_parser_and_no_type_for_strings() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, WithInput)  # no WithInput() needed for the defaults
    by_dest = {a.dest: a for a in parser._actions}
    assert not by_dest["source"].option_strings and by_dest["source"].metavar == "SRC"
    assert by_dest["camera"].default is None and by_dest["camera"].type is None
    assert by_dest["model"].default == "m" and by_dest["model"].type is None
    args = parser.parse_args(["in.mp4", "--rate", "-2"])
    assert args.rate == 2.0
    assert config_from_args(WithInput, args, camera="c.json") == WithInput("in.mp4", "c.json", rate=2.0)


def test_a_variant_renames_the_option_and_names_limit_what_is_read() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, WithInput, names=("model",), variant="pipeline")
    (action,) = [a for a in parser._actions if a.dest != "help"]
    assert action.option_strings == ["--w"] and action.dest == "w" and action.help == "w"
    args = parser.parse_args(["--w", "x"])
    args.rate = 5.0  # another command's option of that name is not read with names=
    conf = config_from_args(WithInput, args, names=("model",), variant="pipeline", source="s", camera="c")
    assert conf == WithInput("s", "c", model="x")


@dataclass(frozen=True)
class Inverted:
    icp: bool = field(default=True, metadata=flag("--no-icp", "no ICP", dest="no_icp", inverse=True))


def test_an_inverse_flag_stores_true_under_its_own_dest_and_clears_the_field() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, Inverted)
    action = next(a for a in parser._actions if a.option_strings == ["--no-icp"])
    assert (action.dest, action.default, action.const) == ("no_icp", False, True)
    assert config_from_args(Inverted, parser.parse_args([])).icp is True
    assert config_from_args(Inverted, parser.parse_args(["--no-icp"])).icp is False
    lazy = argparse.ArgumentParser()
    add_config_arguments(lazy, Inverted, lazy=True)
    assert config_from_args(Inverted, lazy.parse_args([]), base=Inverted(icp=False)).icp is False
