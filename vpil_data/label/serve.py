"""``vpil label serve``: check a labelling session's inputs, then serve its page.

Everything a person could get wrong (the pool, the pairs file, the answers file, an env
that cannot be drawn, a taken port) fails here with one line, before a socket opens. The
web stack (Starlette and uvicorn, the ``vpil[label]`` extra) is imported only to serve.
"""

from __future__ import annotations

import re
import signal
import socket
import tempfile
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


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
MIN_TOKEN = 16
"""The shortest ``--token`` taken: the token is the page's only secret."""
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
        n_pairs: how many pairs are drawn (each episode in one pair at most; default 50); not
            with ``pairs``.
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

    @property
    def loopback(self) -> bool:
        """Whether the page stays on this machine (the host is a loopback address)."""
        return self.host in LOOPBACK_HOSTS or self.host.startswith("127.")

    def validate(self) -> None:
        if not 0 <= self.port <= 65535:
            raise InputError(f"--port must be 0 to 65535, got {self.port}")
        if self.token is not None and not re.fullmatch(rf"[A-Za-z0-9_-]{{{MIN_TOKEN},200}}", self.token):
            raise InputError(f"--token must be {MIN_TOKEN} to 200 letters, digits, '-' or '_' (it is the page's "
                             "only secret); leave it out for a fresh random one")


def open_session(config: LabelServeConfig, store: Store) -> tuple[LabelSession, FrameCache]:
    """The session and frame cache of ``config``, every input checked before a socket opens.

    The answers file is opened (and locked) last, so a refused input leaves no file behind.
    """
    config.validate()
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
    try:  # the frames are cached in the store: a store that cannot take them fails here, not on every page
        cache.folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=cache.folder):
            pass
    except OSError as error:
        raise InputError(f"cannot write the frame cache in store {store.root}: {error.strerror}") from None
    # an env that cannot be drawn, or no OpenGL to draw with, fails here, not on the first page
    Replay(pool.env, 16, 16).close()
    return LabelSession(pairs, out, config.annotator, ids), cache

def serve(config: LabelServeConfig, store: Store, on_ready: Callable[[str], None] = print,
          on_stop: Callable[[str], None] = print, on_warning: Callable[[str], None] = print) -> None:
    """Serve the labelling page until interrupted; ``on_ready`` gets the URL to open, ``on_stop``
    what was kept, ``on_warning`` what the user should know first (a page open to the network).

    On a loopback host the page answers only requests addressed to this machine by name
    (``Host: 127.0.0.1`` or ``localhost``), so a web page elsewhere cannot reach it through a
    name that resolves here (DNS rebinding).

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
    port = listener.getsockname()[1]
    shown = socket.gethostname() if config.host in ("0.0.0.0", "::") else config.host
    host = f"[{shown}]" if ":" in shown else shown
    warning = exposure(config, port)
    if warning:
        on_warning(warning)
    on_ready(f"http://{host}:{port}/?token={quote(token, safe='')}")
    allowed = [*LOOPBACK_HOSTS, config.host] if config.loopback else None
    server = uvicorn.Server(uvicorn.Config(create_app(session, cache, token, allowed_hosts=allowed),
                                           log_level="warning"))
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


def exposure(config: LabelServeConfig, port: int) -> str | None:
    """What to tell the user before a page is served beyond this machine; None on loopback."""
    if config.loopback:
        return None
    return (f"the page listens on {config.host}:{port}: anyone who can reach this machine there and learns the URL's "
            "token can label as this annotator; use --host 127.0.0.1 to keep it on this machine")


def _ignore(number: int, frame: object) -> None:
    """A signal handler that does nothing: uvicorn has handled the signal by the time it calls this."""
