"""The ``vpil`` command: parses options, calls a stage, prints with rich. No logic lives here.

Every stage prints the new artifact's ref as the last line of standard output; progress
and tables go to standard error. Exit status: 0 success, 2 bad input, 1 anything else.
"""

from __future__ import annotations

import functools
import inspect
import os
import shlex
import signal
import sys
from typing import Any, Callable, Sequence

import click
from rich.console import Console
from rich.text import Text
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from vpil_data.artifacts.store import Store
from vpil_data.configs import build, describe
from vpil_data.errors import InputError
from vpil_data.stages.base import MAX_SEEDS, check_seeds

# markup off: paths, refs and messages are printed as they are ("st[/x]" is a valid folder name)
out = Console(highlight=False, markup=False, soft_wrap=True, width=None if sys.stdout.isatty() else 140)
err = Console(stderr=True, highlight=False, markup=False, width=None if sys.stderr.isatty() else 140)


INTERRUPTED = 130
"""The exit status of a command stopped by SIGINT or SIGTERM (128 + SIGINT, as shells report it)."""


def fail(message: str, status: int) -> None:
    """One line on standard error (library messages may carry newlines), then exit."""
    if status == INTERRUPTED:  # stopped by a signal, and the stage has unwound: nothing is left to stop
        # A second SIGINT or SIGTERM from here on would end the process by that signal (status
        # −2) rather than with this status: raised by the handler, it replaces the exit as the
        # stack unwinds; later, it meets the default handler Python restores as it shuts down
        # (seen once in a test run under load). Python leaves an ignored signal ignored.
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, signal.SIG_IGN)
    err.print(Text("error: ", style="bold red") + Text(" ".join(message.split())), soft_wrap=True)
    sys.exit(status)


def handle_errors(command: Callable) -> Callable:
    """Bad input -> one line and status 2; anything else -> one line and status 1."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except InputError as error:
            fail(str(error), 2)
        except KeyboardInterrupt:
            fail("interrupted; nothing was committed to the store", INTERRUPTED)
        except Exception as error:  # noqa: BLE001 - the CLI's last line of defence
            if os.environ.get("VPIL_DEBUG"):
                raise
            fail(f"{type(error).__name__}: {error} (set VPIL_DEBUG=1 for a traceback)", 1)

    return wrapper


class RichProgress:
    """Turns a stage's progress callbacks into rich progress bars on standard error."""

    def __init__(self) -> None:
        self.bars = Progress(TextColumn("{task.description:<9}"), BarColumn(), TaskProgressColumn(),
                             TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                             console=err, transient=False)
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> "RichProgress":
        # live bars on a terminal; into a file or a pipe, where rich would print a blank line
        # before anything else, the bars' last state once, at the end, and only on success
        self.live = err.is_terminal
        if self.live:
            self.bars.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if not self.live:
            if exc[0] is None and self.tasks:
                err.print(self.bars.get_renderable())
            return
        if exc[0] is not None or not self.tasks:  # an error is the last word, on its own line
            self.bars.live.transient = True
        self.bars.__exit__(*exc)

    def __call__(self, task: str, completed: float, total: float | None, **fields: Any) -> None:
        if _stop_requested:
            raise KeyboardInterrupt
        if task not in self.tasks:
            self.tasks[task] = self.bars.add_task(task, total=total, info="")
        info = "  ".join(f"{k}={_short(v)}" for k, v in fields.items() if k in _SHOWN)
        self.bars.update(self.tasks[task], completed=completed, total=total, info=info)


_SHOWN = {"return", "steps_per_s", "ret", "tier", "step", "steps", "d_acc", "eval", "alpha", "done", "running",
          "failed", "left"}


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:,.1f}" if abs(value) >= 10 else f"{value:.3g}"
    return str(value)


def run_stage(stage_run: Callable, config: Any, store: Store, force: bool = False):
    with RichProgress() as progress:
        result = stage_run(config, store, progress=progress, force=force)
    if result.reused:
        err.print(f"found existing {result.artifact.kind} {result.artifact.ref} made from the same config and inputs "
                  "(use --force for a new version)")
    else:
        err.print(f"wrote {result.artifact.kind} {result.artifact.ref} to {result.artifact.path}")
    return result


def print_ref(artifact) -> None:
    """The last line of a stage: a ref every command accepts as it is (kind-qualified where
    another kind holds the same name)."""
    out.print(artifact.store.display_ref(artifact))


class LiveChoice(click.Choice):
    """A choice among values read when the command runs, not when the CLI is imported (the
    registered training methods: a method registered after import is a choice too)."""

    def __init__(self, choices: Callable[[], Sequence[str]]) -> None:
        self._live = choices
        super().__init__(tuple(choices()))

    @property
    def choices(self) -> tuple[str, ...]:
        return tuple(self._live())

    @choices.setter
    def choices(self, value: Sequence[str]) -> None:  # click.Choice sets its list; ours is read each time
        pass


def config_option(config_class: type, path: str, *declarations: str, **overrides: Any) -> Callable:
    """A click option for the config field ``path``: its default, help and choices come from
    the dataclass (:func:`vpil_data.configs.describe`); ``overrides`` add what a field cannot
    say (a type for an optional number, a conversion)."""
    info = describe(config_class, path)
    settings: dict[str, Any] = {"default": info.default, "show_default": info.default is not None, "help": info.help}
    if info.live_choices is not None:
        settings["type"] = LiveChoice(info.live_choices)
    elif info.choices is not None:
        settings["type"] = click.Choice(info.choices)
    elif isinstance(info.default, bool):
        settings["is_flag"] = True
    elif isinstance(info.default, (int, float)):
        settings["type"] = type(info.default)
    settings.update(overrides)
    if settings.get("required"):
        del settings["default"]  # click 8.3 and later take an explicit default=None as given: required would never fire
    return click.option(*declarations, path.replace(".", "__"), **settings)


def parameter_option(function: Callable, parameter: str, *declarations: str, **overrides: Any) -> Callable:
    """A click option for a keyword of a library function (not a config field): its default is
    the function's own."""
    default = inspect.signature(function).parameters[parameter].default
    settings: dict[str, Any] = {"default": default, "show_default": default is not None}
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        settings["type"] = type(default)
    settings.update(overrides)
    return click.option(*declarations, parameter, **settings)


def describe_help(config_class: type, path: str) -> str:
    """The help text of a config field (its docstring entry)."""
    return describe(config_class, path).help


def config_from(config_class: type, options: dict[str, Any], **fields: Any) -> Any:
    """The config from a command's options (named after field paths, ``a__b`` for ``a.b``) and ``fields``."""
    values = {key.replace("__", "."): value for key, value in options.items()}
    return build(config_class, {**values, **fields})


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("--store", "store_dir", type=click.Path(file_okay=False), default=None,
              help="artifact store folder (default: $VPIL_STORE, else ./vpil-store)")
@click.version_option(package_name="vpil")
@click.pass_context
def cli(ctx: click.Context, store_dir: str | None) -> None:
    """vpil: imitation learning from vague pairwise feedback."""
    ctx.obj = Store(store_dir, command=shlex.join(["vpil", *sys.argv[1:]]))


pass_store = click.make_pass_decorator(Store)


_stop_requested: list[int] = []


def _stop(signum: int, frame: Any) -> None:
    """SIGTERM and SIGINT unwind the stage: its draft is removed and nothing is committed.

    The KeyboardInterrupt raised here can land where Python swallows exceptions (a
    finaliser, a logging lock); the request is kept, so the next progress report raises it
    again from the stage's own loop.
    """
    _stop_requested.append(signum)
    raise KeyboardInterrupt


VARIADIC = ("--seeds",)
"""Options that take several values, space-separated (``--seeds 0 1 2``), which click cannot express."""


def gather_variadic(argv: list[str]) -> list[str]:
    """``--seeds 0 1 2`` as ``--seeds 0,1,2``: the numbers after a :data:`VARIADIC` option joined."""
    gathered: list[str] = []
    i = 0
    while i < len(argv):
        gathered.append(argv[i])
        if argv[i] in VARIADIC:
            values = []
            while i + 1 < len(argv) and argv[i + 1].replace(",", "").replace("-", "").isdigit():
                values.append(argv[i + 1])
                i += 1
            gathered.append(",".join(values))
        i += 1
    return gathered


def seed_list(ctx, param, value: str | None) -> list[int] | None:
    """``0,1,2`` or ``0-4`` (from ``--seeds 0 1 2`` or ``--seeds 0-4``) as a list of seeds."""
    if value is None:
        return None
    ranges: list[range] = []
    for part in filter(None, value.split(",")):
        first, _, last = part.partition("-")
        last = last or first
        if not (first.isascii() and first.isdigit() and last.isascii() and last.isdigit()):
            raise click.BadParameter(f"{part!r} is not a seed or a range of seeds such as 0-4")
        if int(first) > int(last):
            raise click.BadParameter(f"{part!r} is an empty range: its first seed is above its last")
        ranges.append(range(int(first), int(last) + 1))
        if sum(map(len, ranges)) > MAX_SEEDS:  # counted before any list is made: 0-99999999999 is cheap to say
            raise click.BadParameter(f"one batch trains at most {MAX_SEEDS} seeds (run several batches)")
    seeds = [seed for span in ranges for seed in span]
    try:
        check_seeds(seeds)
    except InputError as error:
        raise click.BadParameter(f"{error}, e.g. --seeds 0 1 2 or --seeds 0-4") from None
    return seeds


def main() -> None:
    from vpil_cli import commands  # noqa: F401  (registers the commands)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    cli(args=gather_variadic(sys.argv[1:]))
