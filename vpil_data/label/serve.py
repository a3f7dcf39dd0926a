"""``vpil label serve``: check a labelling session's inputs, then serve its page.

Everything a person could get wrong (the pool, the pairs file, the answers file, an env
that cannot be drawn, a taken port) fails here with one line, before a socket opens. The
web stack (Starlette and uvicorn, the ``vpil[label]`` extra) is imported only to serve.
"""

from __future__ import annotations

import signal
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

from vpil_data.artifacts.store import Store, slug
from vpil_data.envs.replay import Replay
from vpil_data.errors import InputError
from vpil_data.kinds import Pool
from vpil_data.label.frames import FrameCache, FrameSettings
from vpil_data.formats.labels import read_pairs
from vpil_data.label.session import LabelSession
from vpil_data.stages.annotate import export_pairs


DEFAULT_PAIRS = 50
"""Pairs drawn when neither ``n_pairs`` nor a pairs file is given."""


@dataclass(frozen=True)
class LabelServeConfig:
    """Settings of ``vpil label serve``.

    Attributes:
        pool: ref of the pool whose episodes are shown.
        annotator: the labeller's name, written on every answer.
        out: the answers file (default ``labels-<annotator>.jsonl``, so two people keep
            two files); an existing one is resumed.
        pairs: a ``vpil annotate export-pairs`` file; without it ``n_pairs`` pairs are drawn
            with ``seed`` (and ``alpha``), exactly as ``export-pairs`` draws them.
        n_pairs: how many pairs are drawn (each episode in one pair at most; default
            :data:`DEFAULT_PAIRS`); not with ``pairs``.
        seed: seeds the draw of the pairs.
        alpha: draw the episodes with this expert ratio, as ``export-pairs --alpha`` does
            (default: uniformly from the pool); not with ``pairs``.
        host: the address to listen on; 127.0.0.1 keeps the page on this machine.
        port: the TCP port (0: any free one).
        token: the secret of the URL (default: a fresh random one each start).
        frames: image size, frame rate and quality of the rendered episodes.
    """

    pool: str
    annotator: str
    out: str | None = None
    pairs: str | None = None
    n_pairs: int | None = None
    seed: int = 0
    alpha: float | None = None
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    frames: FrameSettings = field(default_factory=FrameSettings)

    @property
    def out_path(self) -> Path:
        return Path(self.out or f"labels-{slug(self.annotator)}.jsonl")


def open_session(config: LabelServeConfig, store: Store) -> tuple[LabelSession, FrameCache]:
    """The session and frame cache of ``config``, every input checked before a socket opens.

    The answers file is opened (and locked) last, so a refused input leaves no file behind.
    """
    if not 0 <= config.port <= 65535:
        raise InputError(f"--port must be 0 to 65535, got {config.port}")
    pool = Pool.resolve(store, config.pool)
    ids = [row["id"] for row in pool.episodes()]
    if config.pairs is not None:
        if config.n_pairs is not None or config.alpha is not None:
            raise InputError("--pairs gives the pairs; --n and --alpha draw them: give one or the other")
        pairs = read_pairs(Path(config.pairs), ids)
    else:
        drawn = export_pairs(pool, config.n_pairs or DEFAULT_PAIRS, config.seed, config.alpha)
        pairs = [(p["left"], p["right"]) for p in drawn]
    out = config.out_path
    store.refuse_output_inside(out, "the labels file")
    if not out.parent.is_dir():
        raise InputError(f"{out}: folder {out.parent} does not exist")
    cache = FrameCache(store, pool, config.frames)
    # an env that cannot be drawn, or no OpenGL to draw with, fails here, not on the first page
    Replay(pool.env, 16, 16).close()
    return LabelSession(pairs, out, config.annotator, ids), cache

def serve(config: LabelServeConfig, store: Store, on_ready: Callable[[str], None] = print,
          on_stop: Callable[[str], None] = print) -> None:
    """Serve the labelling page until interrupted; ``on_ready`` gets the URL to open, ``on_stop``
    what was kept.

    The socket is bound here, before uvicorn starts, so the URL printed has the real port
    (``--port 0`` picks a free one) and a taken port is a one-line error.
    """
    try:
        import uvicorn

        from vpil_data.label.server import create_app, new_token
    except ImportError as error:
        raise InputError(f"vpil label serve needs the label extra ({error.name} is missing): "
                         "pip install 'vpil[label]'") from None

    session, cache = open_session(config, store)
    token = config.token or new_token()
    family = socket.AF_INET6 if ":" in config.host else socket.AF_INET
    listener = socket.socket(family, socket.SOCK_STREAM)
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((config.host, config.port))
    except OSError as error:
        listener.close()
        session.close()
        raise InputError(f"cannot listen on {config.host}:{config.port}: {error.strerror or error}") from None
    host = f"[{config.host}]" if family == socket.AF_INET6 else config.host
    on_ready(f"http://{host}:{listener.getsockname()[1]}/?token={quote(token, safe='')}")
    server = uvicorn.Server(uvicorn.Config(create_app(session, cache, token), log_level="warning"))
    # uvicorn catches Ctrl-C and SIGTERM itself, shuts down, then re-raises the signal to the
    # handlers it found: with the CLI's (which raise KeyboardInterrupt to unwind a stage) that
    # lands inside its event loop. Nothing here needs unwinding (every answer is on disk),
    # so while it serves the handlers it finds do nothing.
    quiet = threading.current_thread() is threading.main_thread()
    handlers = {number: signal.signal(number, _ignore)
                for number in (signal.SIGINT, signal.SIGTERM)} if quiet else {}
    try:
        server.run(sockets=[listener])
    finally:
        for number, handler in handlers.items():
            signal.signal(number, handler)
        listener.close()
        session.close()
    on_stop(f"stopped: {session.done} of {len(session.pairs)} pairs answered in {session.out}")


def _ignore(number: int, frame: object) -> None:
    """A signal handler that does nothing: uvicorn has handled the signal by the time it calls this."""
