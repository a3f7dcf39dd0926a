"""What every config dataclass offers its callers: each field's default, help and choices, in one place.

A stage's settings live in a frozen dataclass whose docstring documents each field under
``Attributes:`` (``name: text``, or ``a, b: text`` for a group), and whose fields may carry
``metadata={"choices": (...)}``. The command line builds its options from these
(:func:`describe`), so ``vpil X --help``, the Python API and the config cannot drift, and
:func:`build` turns flat option values (nested fields spelled ``adversarial.ppo``) back
into the config.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from vpil_data.errors import InputError

_ENTRY = re.compile(r"^(?P<names>[a-z_][a-z0-9_]*(?:, [a-z_][a-z0-9_]*)*):\s*(?P<text>.*)$")


def field_help(cls: type) -> dict[str, str]:
    """Each field's text from the ``Attributes:`` section of ``cls``'s docstring, joined into one line."""
    doc = inspect.getdoc(cls) or ""
    if "Attributes:" not in doc:
        return {}
    helps: dict[str, list[str]] = {}
    current: list[str] = []
    for line in doc.split("Attributes:", 1)[1].splitlines():
        if not line.strip():
            continue
        if not line.startswith(" "):
            break  # the next section
        entry = _ENTRY.match(line.strip()) if line.startswith("    ") and not line.startswith("     ") else None
        if entry:
            current = [entry["text"]]
            for name in entry["names"].split(", "):
                helps[name] = current
        else:
            current.append(line.strip())
    return {name: _plain(" ".join(parts)) for name, parts in helps.items()}


def _plain(text: str) -> str:
    """Docstring markup as terminal text: ``x`` -> x, :func:`~a.b` -> b."""
    text = re.sub(r":[a-z]+:`~?(?:[\w.]*\.)?([^`]+)`", r"\1", text)
    return text.replace("``", "")


@dataclass(frozen=True)
class FieldInfo:
    """One (possibly nested) field of a config: what an option made from it needs."""

    path: str
    default: Any
    help: str
    choices: tuple[str, ...] | None
    live_choices: Callable[[], Sequence[str]] | None = None  # choices that grow at run time (registered methods)


def _owner(cls: type, path: str) -> tuple[type, dataclasses.Field]:
    *parents, name = path.split(".")
    owner = cls
    for parent in parents:
        owner = type(_default(_fields(owner)[parent]))
    if name not in _fields(owner):
        raise KeyError(f"{cls.__name__} has no field {path!r}")
    return owner, _fields(owner)[name]


def _fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None  # a required field: no default


def describe(cls: type, path: str) -> FieldInfo:
    """The default, help text and choices of the field ``path`` (``"steps"``, ``"adversarial.ppo"``)."""
    owner, f = _owner(cls, path)
    text = field_help(owner).get(f.name, "")
    choices = f.metadata.get("choices")
    live = choices if callable(choices) else None
    if live is not None:
        choices = live()
    return FieldInfo(path, _default(f), text, tuple(choices) if choices is not None else None, live)


def build(cls: type, values: dict[str, Any], base: Any = None) -> Any:
    """``cls`` from flat values whose keys are field paths (``"adversarial.discriminator.learning_rate"``).

    A nested config starts from the value given for it (``"adversarial.ppo"``: a preset) or
    its default, and takes the deeper values on top; with ``base`` the values replace its own.
    """
    direct: dict[str, Any] = {}
    deeper: dict[str, dict[str, Any]] = {}
    known = _fields(cls)
    for key, value in values.items():
        head, _, rest = key.partition(".")
        if head not in known or (rest and not dataclasses.is_dataclass(_default(known[head]))):
            raise InputError(f"{cls.__name__} has no setting {key!r}")
        if rest:
            deeper.setdefault(head, {})[rest] = value
        else:
            direct[key] = value
    for head, inner in deeper.items():
        start = direct[head] if head in direct else (getattr(base, head) if base is not None
                                                     else _default(_fields(cls)[head]))
        direct[head] = build(type(start), inner, base=start)
    return cls(**direct) if base is None else dataclasses.replace(base, **direct)


def check_types(config: Any, where: str = "") -> None:
    """A one-line :class:`InputError` for the first field of ``config`` (a frozen config dataclass,
    nested ones included) whose value is not of its declared type: what the CLI's option types
    refuse, said for a config built another way (a sweep spec, a Python call). ``bool`` is not
    an ``int``, a ``float`` must be finite, a tuple's items are checked, and a field with
    ``choices`` must hold one of them."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        path, value = f"{where}{f.name}", getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            check_types(value, f"{path}.")
            continue
        if not _is(value, hints[f.name]):
            raise InputError(f"{path} = {_shown(value)} is not {_named(hints[f.name])}")
        choices = f.metadata.get("choices")
        choices = choices() if callable(choices) else choices
        if choices is not None and value is not None and value not in choices:
            raise InputError(f"{path} = {_shown(value)} is not one of {', '.join(map(str, choices))}")


def _is(value: Any, hint: Any) -> bool:
    origin, arguments = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_is(value, a) for a in arguments)
    if hint is type(None):
        return value is None
    if hint is Any:
        return True
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(arguments) == 2 and arguments[1] is Ellipsis:
            return all(_is(v, arguments[0]) for v in value)
        return len(arguments) == len(value) and all(_is(v, a) for v, a in zip(value, arguments))
    if origin is not None:  # other generics (dict, Mapping, ...): the container type alone
        return isinstance(value, origin)
    return isinstance(value, hint) if isinstance(hint, type) else True


def _named(hint: Any) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_named(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "none"
    if hint is float:
        return "a finite number"
    if typing.get_origin(hint) is tuple:
        return f"a list of {_named(typing.get_args(hint)[0])}s"
    return {int: "a whole number", str: "a string", bool: "true or false"}.get(hint, getattr(hint, "__name__", str(hint)))


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "…"
