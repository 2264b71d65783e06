"""A command line generated from a configuration dataclass, TOML files under it, and the effective
configuration written back as TOML.

Every default lives once, in the dataclass: a field's type makes the option's parser, its default
the option's default, and the docstring under it (a string literal right after the field, as
CleanRL and tyro read them) the option's help, so ``--help`` shows the real defaults. A field may
rename its option or give it a parser through ``option(...)`` metadata; nested dataclasses become
argument groups. ``--config FILE`` (TOML, keys = field names, a table per nested dataclass) sets
values first and the command line goes on top.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import enum
import inspect
import itertools
import re
import sys
import textwrap
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

_OPTION = "cli"


@dataclasses.dataclass(frozen=True)
class Option:
    """How one field appears on the command line (all optional)."""

    flag: str | None = None
    """Its flag instead of ``--field-name``."""
    parse: Callable[[str], Any] | None = None
    """Turns the text into the value (instead of one derived from the type)."""
    show: Callable[[Any], Any] | None = None
    """Turns the value into what a TOML file holds (instead of one derived from the type)."""
    negate: str | None = None
    """For a bool: the flag that sets it False (e.g. ``--no-progress``); ``flag`` (or ``--field-name``) sets it True."""
    repeat: bool = False
    """A tuple given by repeating the flag (``--connect a --connect b``) instead of commas."""
    hidden: bool = False
    """Not an option (set by the program, or only through a file)."""


def option(**kwargs: Any) -> dict[str, Option]:
    """Field metadata: ``field(default=..., metadata=option(flag="--env"))``."""
    return {_OPTION: Option(**kwargs)}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass, with its whitespace folded to one line."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0]
    assert isinstance(body, ast.ClassDef)
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body.body):
        documented = isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and documented:
            text = after.value.value  # type: ignore[attr-defined]
            if isinstance(text, str):
                docs[node.target.id] = " ".join(text.split())
    return docs


def _first_sentences(text: str, most: int = 160) -> str:
    """The docstring's opening sentences, up to about ``most`` characters (the rest is for readers of the code)."""
    sentences = re.split(r"(?<=\.)\s+(?=[A-Z])", text)
    kept = sentences[0]
    for sentence in sentences[1:]:
        if len(kept) + len(sentence) > most:
            break
        kept += " " + sentence
    return kept


def _options(f: dataclasses.Field[Any]) -> Option:
    found = f.metadata.get(_OPTION)
    return found if isinstance(found, Option) else Option()


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))


def _optional(hint: Any) -> tuple[Any, bool]:
    """``X | None`` as ``(X, True)``; anything else as ``(hint, False)``."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return hint, False


def _scalar_parser(hint: Any) -> Callable[[str], Any]:
    if hint is bool:
        return _bool
    if isinstance(hint, type) and issubclass(hint, (enum.Enum, int, float, str, Path)):
        return hint
    raise TypeError(f"no command-line parser for {hint!r}: give the field option(parse=...)")


def _bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {text!r}")


def _parser_for(hint: Any) -> Callable[[str], Any]:
    inner, optional = _optional(hint)
    if typing.get_origin(inner) is tuple:
        element = _scalar_parser(typing.get_args(inner)[0])
        parse: Callable[[str], Any] = lambda text: tuple(element(v.strip()) for v in text.split(",") if v.strip())  # noqa: E731
    else:
        parse = _scalar_parser(inner)
    if optional:
        return lambda text: None if text.strip().lower() in ("", "none") else parse(text)
    return parse


def _argparse_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def convert(text: str) -> Any:
        try:
            return parse(text)
        except (ValueError, KeyError) as error:  # argparse reports ArgumentTypeError with the option's name
            raise argparse.ArgumentTypeError(str(error)) from None

    return convert


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def flag_of(cls: type, name: str) -> str:
    """The command-line flag of field ``name`` of ``cls`` (its own ``flag``, else ``--field-name``)."""
    found = next((f for f in dataclasses.fields(cls) if f.name == name), None)
    own = _options(found).flag if found is not None else None
    return own or _flag(name)


def command_line(cls: type, name: str, value: Any) -> list[str]:
    """The options that set field ``name`` of ``cls`` to ``value``, given as a ``config.json`` holds it (enums as their
    values): ``["--no-reward-clip"]``, ``["--seed", "3"]``, ``["--gate-types", "rating,comparison"]``."""
    found = next(f for f in dataclasses.fields(cls) if f.name == name)
    opts, flag = _options(found), flag_of(cls, name)
    if isinstance(value, bool) and opts.negate:
        return [flag if value else opts.negate]
    if isinstance(value, bool):
        return [flag] if value else []
    return [flag, _option_text(found, value)]


def _dest(prefix: str, name: str) -> str:
    return f"{prefix}{name}"


def add_options(
    parser: argparse.ArgumentParser, cls: type, *, prefix: str = "", defaults: Mapping[str, Any] | None = None
) -> None:
    """An option per field of ``cls`` (recursively; a nested dataclass becomes an argument group
    whose fields are stored as ``<field>.<sub>``). Required fields (no default) are required options.

    Args:
        defaults: a command's own defaults for some fields, by dotted name (e.g. a labelling
            server's fewer clusters); the dataclass's otherwise.
    """
    defaults = defaults or {}
    docs = field_docs(cls)
    hints = _hints(cls)
    group: Any = parser if not prefix else parser.add_argument_group(prefix.rstrip(".").replace("_", " "))
    for f in dataclasses.fields(cls):
        opts = _options(f)
        if opts.hidden or not f.init:
            continue
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            add_options(parser, hint, prefix=f"{prefix}{f.name}.", defaults=defaults)  # type: ignore[arg-type]
            continue
        dest = _dest(prefix, f.name)
        flag = opts.flag or _flag(f.name)
        help_text = _first_sentences(docs.get(f.name, ""))
        no_default = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        required = no_default and dest not in defaults
        default = defaults[dest] if dest in defaults else None if required else _default(f)
        if hint is bool and opts.negate:
            # Both flags, whichever the default: a command that pins either state keeps working when
            # the default changes (--no-reward-clip did, once the clip went off, diagnosis.md H9g).
            state = f"{flag} turns on, {opts.negate} off; {'on' if default else 'off'} by default"
            group.add_argument(flag, opts.negate, dest=dest, action=_Switch, off=opts.negate,
                               help=f"{help_text} ({state})")  # fmt: skip
            parser.set_defaults(**{dest: bool(default)})
            continue
        if hint is bool and default is False and not opts.parse:
            group.add_argument(flag, dest=dest, action="store_true", help=help_text)
            continue
        parse = opts.parse or _parser_for(hint)
        shown = "required" if required else f"default: {shown_value(f, default)}"
        metavar = flag.lstrip("-").upper().replace("-", "_")
        kwargs: dict[str, Any] = {"dest": dest, "type": _argparse_type(parse), "help": f"{help_text} ({shown})",
                                  "metavar": metavar}  # fmt: skip
        inner, _ = _optional(hint)
        if isinstance(inner, type) and issubclass(inner, enum.Enum) and not opts.parse:
            kwargs["choices"] = list(inner)
            kwargs["metavar"] = "{" + ",".join(str(m.value) for m in inner) + "}"
        if opts.repeat:
            element = _scalar_parser(typing.get_args(inner)[0])
            kwargs.update(type=_argparse_type(element), action=_Repeated)
        if required:
            group.add_argument(flag, required=True, **kwargs)
        else:
            group.add_argument(flag, default=default, **kwargs)


def shown_value(f: dataclasses.Field[Any], value: Any) -> str:
    """A value as one writes it on the command line (``rating,comparison``, ``128,128``, ``none``)."""
    show = _options(f).show
    return _option_text(f, show(value) if show is not None else value)


def _option_text(f: dataclasses.Field[Any], value: Any) -> str:
    """``value``, already in its field's own form (after ``show``, or as ``config.json`` holds it), as text."""
    if value is None:
        return "none"
    if isinstance(value, enum.Enum):
        return str(value.value)
    if isinstance(value, (list, tuple)):
        return ",".join(shown_value(f, v) if isinstance(v, enum.Enum) else str(v) for v in value) or "none"
    if isinstance(value, dict):
        return ",".join(f"{k}={v}" for k, v in value.items()) or "none"
    return str(value)


class _Switch(argparse.Action):
    """A bool with a flag for each state (``--reward-clip`` / ``--no-reward-clip``): the last one given wins."""

    def __init__(self, option_strings: Sequence[str], dest: str, off: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, **kwargs)
        self.off = off

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:  # fmt: skip
        setattr(namespace, self.dest, option_string != self.off)


class _Repeated(argparse.Action):
    """A tuple from a repeated flag: the first use replaces the default (or a file's value)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:  # fmt: skip
        given = f"_given_{self.dest}"
        current = getattr(namespace, self.dest) if getattr(namespace, given, False) else ()
        setattr(namespace, given, True)
        setattr(namespace, self.dest, (*current, values))


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[misc,operator]


def build(cls: type[Any], values: Mapping[str, Any]) -> Any:
    """An instance of ``cls`` from parsed values (keys ``<field>`` and ``<field>.<sub>``); missing
    fields keep the dataclass defaults."""
    return _build(cls, values, "")


def _build(cls: type[Any], values: Mapping[str, Any], prefix: str) -> Any:
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        hint = hints[f.name]
        key = _dest(prefix, f.name)
        if dataclasses.is_dataclass(hint):
            kwargs[f.name] = _build(hint, values, f"{key}.")  # type: ignore[arg-type]
        elif key in values:
            value = values[key]
            if isinstance(value, list) and typing.get_origin(_optional(hint)[0]) is tuple:
                value = tuple(value)
            kwargs[f.name] = value
    return cls(**kwargs)


def read_toml(path: Path, cls: type) -> dict[str, Any]:
    """A TOML file's values as dotted keys, each checked against ``cls``'s fields and parsed like the
    command line would (``ValueError`` naming the file and the key otherwise)."""
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path}: {error}") from None
    return _flatten(data, cls, "", path)


def _flatten(data: Mapping[str, Any], cls: type, prefix: str, path: Path) -> dict[str, Any]:
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    flat: dict[str, Any] = {}
    for name, value in data.items():
        if name not in fields:
            known = ", ".join(sorted(fields))
            raise ValueError(f"{path}: unknown setting {prefix}{name!s} (known here: {known})")
        hint = hints[name]
        key = _dest(prefix, name)
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ValueError(f"{path}: {key} is a table of settings")
            flat.update(_flatten(value, hint, f"{key}.", path))  # type: ignore[arg-type]
            continue
        flat[key] = _from_file(value, hint, _options(fields[name]), key, path)
    return flat


def _from_file(value: Any, hint: Any, opts: Option, key: str, path: Path) -> Any:
    """A file value as the field's type: strings go through the option's parser, lists element-wise."""
    try:
        if opts.parse is not None:
            return opts.parse(value if isinstance(value, str) else _as_text(value))
        inner, optional = _optional(hint)
        if value is None and optional:
            return None
        if typing.get_origin(inner) is tuple:
            element = _scalar_parser(typing.get_args(inner)[0])
            items = value if isinstance(value, list) else str(value).split(",")
            return tuple(element(v) if isinstance(v, str) else _checked(v, typing.get_args(inner)[0]) for v in items)
        if isinstance(value, str):
            return _parser_for(hint)(value)
        return _checked(value, inner)
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: {key}: {error}") from None


def _checked(value: Any, hint: Any) -> Any:
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return hint(value)
    if (isinstance(hint, type) and not isinstance(value, hint)) or (hint is int and isinstance(value, bool)):
        raise TypeError(f"expected {getattr(hint, '__name__', hint)}, got {value!r}")
    return value


def _as_text(value: Any) -> str:
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    if isinstance(value, dict):
        return ",".join(f"{k}={v}" for k, v in value.items())
    return str(value)


def parse_args(
    parser: argparse.ArgumentParser, cls: type, argv: Sequence[str] | None, defaults: Mapping[str, Any] | None = None
) -> tuple[argparse.Namespace, dict[str, Any]]:
    """Parse ``argv`` with ``--config FILE`` values as defaults under it; the namespace and the
    values for ``build`` (every option of ``cls``, by dotted key). ``defaults``: the command's own,
    as given to ``add_options`` (they also fill fields that have no option)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=Path, default=None)
    known, _ = pre.parse_known_args(argv)
    if known.config is not None:
        try:
            from_file = read_toml(known.config, cls)
        except ValueError as error:
            parser.error(str(error))
        parser.set_defaults(**from_file)
        for action in parser._actions:  # a required setting the file gives is no longer required
            if action.dest in from_file:
                action.required = False
    args = parser.parse_args(argv)
    values = {**(defaults or {}), **{k: v for k, v in vars(args).items() if _is_field(cls, k)}}
    return args, values


def _is_field(cls: type, dotted: str) -> bool:
    name, _, rest = dotted.partition(".")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        return False
    hint = _hints(cls)[name]
    return _is_field(hint, rest) if rest and isinstance(hint, type) and dataclasses.is_dataclass(hint) else not rest


def add_config_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="TOML file of settings (field names as keys); options given here go on top")  # fmt: skip


# --- the effective configuration, written back ---------------------------------------------------


def to_toml(config: Any) -> str:
    """A configuration dataclass as TOML that ``--config`` reads back to the same values."""
    scalars, tables = _toml_fields(config)
    lines = [f"{k} = {v}" for k, v in scalars]
    for name, sub in tables:
        lines += ["", f"[{name}]", *(f"{k} = {v}" for k, v in _toml_fields(sub)[0])]
    return "\n".join(lines) + "\n"


def _toml_fields(config: Any) -> tuple[list[tuple[str, str]], list[tuple[str, Any]]]:
    scalars: list[tuple[str, str]] = []
    tables: list[tuple[str, Any]] = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            tables.append((f.name, value))
            continue
        show = _options(f).show
        shown = show(value) if show is not None else value
        if shown is None:  # TOML has no null: absent when None is the default, else the word the parser reads
            if f.default is not None and f.default is not dataclasses.MISSING:
                scalars.append((f.name, '"none"'))
            continue
        scalars.append((f.name, _toml_value(shown)))
    return scalars, tables


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, enum.Enum):
        return _toml_value(value.value)
    if isinstance(value, (int, float)):
        return repr(value) if value == value and abs(value) != float("inf") else f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        pairs = (f"{_toml_value(str(getattr(k, 'value', k)))} = {_toml_value(v)}" for k, v in value.items())
        return "{" + ", ".join(pairs) + "}"
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'
