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
import re
from dataclasses import dataclass
from typing import Any, Callable, Sequence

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
    for key, value in values.items():
        head, _, rest = key.partition(".")
        if rest:
            deeper.setdefault(head, {})[rest] = value
        else:
            direct[key] = value
    for head, inner in deeper.items():
        start = direct[head] if head in direct else (getattr(base, head) if base is not None
                                                     else _default(_fields(cls)[head]))
        direct[head] = build(type(start), inner, base=start)
    return cls(**direct) if base is None else dataclasses.replace(base, **direct)
