"""Command-line options declared once, on the configuration field they set.

A stage's ``config.py`` declares each user-facing setting as a dataclass field whose metadata holds
its flag (:func:`flag`); the stage's ``cli.py`` then adds every such field to a parser with
:func:`add_config_arguments` and builds the configuration back with :func:`config_from_args`. The
flag's name, help, metavar, choices and unit live in one place, next to the default they show.

A field without a default (a required input such as ``IngestConfig.input``) shows ``None``; a flag
whose name has no leading ``-`` is a positional argument. One field may appear under another flag in
another command (``--depth-model`` in ``reconstruct`` for the depth command's ``--model``): its
``variants`` hold those overrides, picked by ``variant=``.

Only the standard library is imported here, so building ``arthrosplat --help`` stays instant and a
``config.py`` that uses this stays free of torch.

Example:
    >>> import argparse
    >>> from dataclasses import dataclass, field
    >>> @dataclass(frozen=True)
    ... class Demo:
    ...     steps: int = field(default=10, metadata=flag("--steps", "steps (default: %(default)s)", metavar="N"))
    ...     fast: bool = field(default=False, metadata=flag("--fast", "skip the slow part"))
    >>> parser = argparse.ArgumentParser()
    >>> add_config_arguments(parser, Demo)
    >>> config_from_args(Demo, parser.parse_args(["--steps", "3"]))
    Demo(steps=3, fast=False)
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from arthrosplat.errors import ArthrosplatError


class ConfigError(ArthrosplatError, ValueError):
    """A configuration value that cannot work, raised when the configuration is built.

    A ``ValueError`` for library callers (kornia's convention for misuse) and an
    :class:`~arthrosplat.errors.ArthrosplatError` for the command line, which prints it as one line
    and exits 2, since there the value came from the user's flags or manifest.
    """


@dataclass(frozen=True)
class Flag:
    """How one configuration field appears on the command line.

    Attributes:
        name: the option, e.g. ``"--max-points"``.
        help: its help text; ``%(default)s`` shows the field's default.
        metavar: the placeholder in the usage line (``"N"``, ``"PX"``), or ``None``.
        choices: the accepted values, or ``None`` for any value of the field's type.
        dest: the ``argparse`` destination when it must differ from the field's name.
        negative: for a boolean, the option that sets it to ``False`` (``"--no-flat"``), or ``None``.
        negative_help: that option's help.
        unit: the unit of the value (``"px"``, ``"mm"``, ``"share"``), for documentation.
        type: the function that parses the value (argparse's ``type``) instead of the field's
            annotation (``int``, ``float``; a ``str`` field gets none, as a hand-written option has).
        variants: ``{variant: {attribute: value}}``: how the option reads in another command
            (its ``name``, ``help``, ``dest``…), chosen by ``variant=`` of :func:`add_config_arguments`
            and :func:`config_from_args`.
        inverse: for a boolean, the option is the field's negation: it stores ``True`` under ``dest``
            (default ``False``) and the field becomes ``False`` (``--no-icp`` for ``icp=True``).
    """

    name: str
    help: str
    metavar: str | None = None
    choices: tuple[Any, ...] | None = None
    dest: str | None = None
    negative: str | None = None
    negative_help: str | None = None
    unit: str | None = None
    type: Callable[[str], Any] | None = None
    variants: Mapping[str, Mapping[str, Any]] | None = dataclasses.field(default=None, compare=False, hash=False)
    inverse: bool = False

    def as_variant(self, variant: str | None) -> Flag:
        """This flag as it reads in ``variant`` (itself for ``None`` or a variant it does not have)."""
        if variant is None or not self.variants or variant not in self.variants:
            return self
        return dataclasses.replace(self, **self.variants[variant])

    @property
    def positional(self) -> bool:
        """Whether the flag is a positional argument (``"input"``, shown by its metavar)."""
        return not self.name.startswith("-")


#: The metadata key under which a field's :class:`Flag` is stored.
FLAG_KEY = "flag"


def flag(name: str, help: str, **options: Any) -> dict[str, Flag]:
    """Field metadata declaring ``name`` as the field's option (see :class:`Flag` for ``options``).

    Use as ``field(default=..., metadata=flag("--steps", "steps (default: %(default)s)"))``.
    """
    if "choices" in options and options["choices"] is not None:
        options["choices"] = tuple(options["choices"])
    return {FLAG_KEY: Flag(name, help, **options)}


class Default:
    """A default left as the user did not give it, shown by ``--help`` as ``value``.

    For options whose real default depends on another option (a preset): :func:`config_from_args`
    then keeps the base configuration's value instead of this one.
    """

    def __init__(self, value: Any) -> None:
        self.value = value

    def __str__(self) -> str:
        return str(self.value)

    def __repr__(self) -> str:
        return f"Default({self.value!r})"


def given(value: Any) -> Any:
    """``value`` as the user gave it, or ``None`` when it is a :class:`Default` left unchanged."""
    return None if isinstance(value, Default) else value


def flagged_fields(config_class: type, variant: str | None = None) -> list[tuple[dataclasses.Field[Any], Flag]]:
    """The fields of ``config_class`` that carry a :class:`Flag` (as it reads in ``variant``), in
    declaration order."""
    return [
        (f, f.metadata[FLAG_KEY].as_variant(variant))
        for f in dataclasses.fields(config_class)
        if FLAG_KEY in f.metadata
    ]


def _required(field: dataclasses.Field[Any]) -> bool:
    """Whether ``field`` has no default (the caller must give it)."""
    return field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING


def _default_of(field: dataclasses.Field[Any]) -> Any:
    """``field``'s declared default (``None`` for a required field)."""
    if field.default is not dataclasses.MISSING:
        return field.default
    return None if field.default_factory is dataclasses.MISSING else field.default_factory()


def _dest(field: dataclasses.Field[Any], option: Flag) -> str:
    return option.dest or field.name


def _value_type(config_class: type, field: dataclasses.Field[Any]) -> Any:
    """The parser's ``type`` for ``field``: its annotation without ``None`` (``int | None`` → ``int``)."""
    hint = typing.get_type_hints(config_class)[field.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    kind = args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) and args else hint
    return None if kind is str else kind  # argparse keeps a string as it is


def add_config_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    config_class: type,
    *,
    names: Iterable[str] | None = None,
    defaults: Any = None,
    lazy: bool = False,
    variant: str | None = None,
) -> None:
    """Add an option for every flagged field of ``config_class`` (or of ``names``, in that order).

    Args:
        parser: the parser or argument group to add to.
        config_class: a dataclass whose fields carry :func:`flag` metadata.
        names: field names to add, in this order; ``None``: every flagged field in declaration order.
        defaults: the instance whose values are shown as defaults; ``None``: ``config_class()``, or
            the declared defaults when ``config_class`` has required fields (those show ``None``).
        lazy: wrap every default in :class:`Default`, so that :func:`config_from_args` can tell a value
            left alone from one given equal to the default (needed when a preset supplies the base).
        variant: add the options as they read in this command (:attr:`Flag.variants`).
    """
    fields = dataclasses.fields(config_class)
    if defaults is None and not any(_required(f) for f in fields):
        defaults = config_class()
    declared = {f.name: (f, option) for f, option in flagged_fields(config_class, variant)}
    for name in declared if names is None else names:
        if name not in declared:
            raise ValueError(f"{config_class.__name__}.{name} has no flag metadata")
        field, option = declared[name]
        kind = option.type or _value_type(config_class, field)
        if option.positional:
            parser.add_argument(
                option.name, type=kind, metavar=option.metavar, choices=option.choices, help=option.help
            )
            continue
        if _required(field):
            value = None
        else:
            value = _default_of(field) if defaults is None else getattr(defaults, field.name)
        shown = Default(value) if lazy else value
        common: dict[str, Any] = {"dest": _dest(field, option), "default": shown, "help": option.help}
        if kind is bool and option.inverse:
            common["default"] = Default(not value) if lazy else not value
            parser.add_argument(option.name, action="store_true", **common)
            continue
        if kind is bool:
            parser.add_argument(
                option.name, action="store_false" if value and not option.negative else "store_true", **common
            )
            if option.negative:
                parser.add_argument(
                    option.negative, dest=common["dest"], action="store_false", help=option.negative_help
                )
            continue
        parser.add_argument(option.name, type=kind, metavar=option.metavar, choices=option.choices, **common)


def config_from_args(
    config_class: type,
    args: argparse.Namespace,
    *,
    base: Any = None,
    names: Iterable[str] | None = None,
    variant: str | None = None,
    **overrides: Any,
) -> Any:
    """``base`` (default ``config_class()``) with every flagged field the parser has in ``args``.

    Values wrapped in :class:`Default` (``lazy`` options left alone) keep ``base``'s value;
    ``overrides`` are applied last. ``names``: read only these fields (``None``: every flagged one);
    ``variant``: the options as :func:`add_config_arguments` added them. Without ``base``, a class
    with required fields is built from ``args`` and ``overrides`` alone. Construction validates
    (``__post_init__``).
    """
    wanted = None if names is None else set(names)
    changes: dict[str, Any] = {}
    for field, option in flagged_fields(config_class, variant):
        dest = _dest(field, option)
        if wanted is not None and field.name not in wanted:
            continue
        if hasattr(args, dest) and given(getattr(args, dest)) is not None:
            changes[field.name] = not getattr(args, dest) if option.inverse else getattr(args, dest)
    changes.update(overrides)
    if base is None and any(_required(f) for f in dataclasses.fields(config_class)):
        return config_class(**changes)
    start = config_class() if base is None else base
    return dataclasses.replace(start, **changes)
