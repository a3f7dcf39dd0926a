"""The labelling page's web app (Starlette, served by uvicorn): ``vpil label serve``.

Routes (every one needs the session's token, as ``?token=`` or the ``X-Vpil-Token`` header):

* ``GET /`` the page;
* ``GET /api/state`` who labels, how many pairs are done, the current pair's episode ids;
* ``GET /api/frames/{pair}/{side}`` the rendered frames of the left or right episode of a
  pair: the only way to a picture, by pair index and side, so no request names a file or
  an episode and no path from a request reaches the file system;
* ``POST /api/answer`` ``{"pair", "key", "verdict"}``: ``key`` is the opaque name
  ``/api/state`` gave the current pair, so a stale tab cannot answer the wrong pair and the
  page never learns episode ids (a pool numbers its episodes tier by tier);
* ``POST /api/undo`` ``{"done"}`` removes the last answer, if the page has seen ``done`` answers.

A wrong token is 403, an unknown pair or side 404, a body that is not a JSON object of
exactly those fields 400, an answer for another pair than the current one (or a stale
undo) 409, a body over 4 KB 413, a disk that cannot take the answer 500; each with
``{"error": "..."}`` and nothing written. Frames are sent with only what the page plays
them by, and never cached by the browser (their URL names a pair of this session, not an
episode). After each state request the episodes of every pair not yet answered are rendered
in the background, in order, so the next page usually finds its frames in the cache.
"""

from __future__ import annotations

import contextlib
import json
import secrets
from typing import Sequence
from concurrent.futures import ThreadPoolExecutor
from importlib.resources import files

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.routing import Route

from vpil_data.errors import InputError
from vpil_data.label.frames import FrameCache
from vpil_data.label.session import AnswerRejected, AnswersFileError, LabelSession

MAX_BODY_BYTES = 4096
SIDES = ("left", "right")
_ANSWER_FIELDS = {"pair", "key", "verdict"}


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def create_app(session: LabelSession, frames: FrameCache, token: str, prefetch: bool = True,
               allowed_hosts: Sequence[str] | None = None) -> Starlette:
    """The ASGI app of one labelling session.

    :param session: the pairs and the answers file.
    :param frames: renders and caches the pool's episodes.
    :param token: the secret every request must carry (see :func:`new_token`).
    :param prefetch: render the pairs not yet answered in the background after each state request.
    :param allowed_hosts: the ``Host`` headers answered (Starlette's ``TrustedHostMiddleware``);
        None answers any (a test client's ``testserver``).
    """
    page = files("vpil_data.label").joinpath("page.html").read_text(encoding="utf-8")
    background = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vpil-render")

    def authorised(request: Request) -> bool:
        given = request.headers.get("x-vpil-token") or request.query_params.get("token") or ""
        return secrets.compare_digest(given.encode(), token.encode())

    def guarded(endpoint):
        async def handle(request: Request) -> Response:
            if not authorised(request):
                return _error(403, "wrong or missing token: open the URL vpil label serve printed")
            return await endpoint(request)
        return handle

    queued: set[int] = set()

    def warm_up() -> None:
        # Every pair from the current one on, in order, on one thread: while a person watches a
        # pair the next ones render, and a page request for an episode being rendered waits for
        # it (FrameCache renders each episode once) instead of rendering it twice.
        current = session.current
        if current is None:
            return
        for pair in session.pairs[current.index:]:
            for episode in (pair.left, pair.right):
                if episode not in queued:
                    queued.add(episode)
                    background.submit(frames.get, episode)

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    async def state(request: Request) -> Response:
        if prefetch:
            warm_up()
        return JSONResponse(session.state())

    async def episode_frames(request: Request) -> Response:
        number, side = request.path_params["pair"], request.path_params["side"]
        # read here, after the token check: the route's own int convertor would parse 4,400
        # digits for anyone, unauthenticated, and fail with a 500
        index = int(number) if number.isascii() and number.isdigit() and len(number) <= 9 else -1
        if not 0 <= index < len(session.pairs):
            return _error(404, f"no pair {number[:20]}: the session has pairs 0 to {len(session.pairs) - 1}")
        if side not in SIDES:
            return _error(404, f"side must be left or right, got {side!r}")
        pair = session.pairs[index]
        try:
            rendered = await run_in_threadpool(frames.get, pair.left if side == "left" else pair.right)
        except InputError as error:  # an episode that does not replay: the pool's problem, said plainly
            return _error(422, str(error))
        return Response(rendered.for_page(key=session.key(pair), side=side), media_type="application/octet-stream",
                        headers={"Cache-Control": "no-store"})

    async def read_body(request: Request) -> dict | Response:
        declared = request.headers.get("content-length", "0")
        if not declared.isdigit() or int(declared) > MAX_BODY_BYTES:
            return _error(413, f"request body over {MAX_BODY_BYTES} bytes")
        body = await request.body()
        if len(body) > MAX_BODY_BYTES:
            return _error(413, f"request body over {MAX_BODY_BYTES} bytes")
        try:
            document = json.loads(body or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError):
            return _error(400, "the request body is not JSON")
        if not isinstance(document, dict):
            return _error(400, "the request body must be a JSON object")
        return document

    def refused(error: AnswerRejected | AnswersFileError) -> Response:
        if isinstance(error, AnswersFileError):
            return _error(500, str(error))
        return _error(409 if error.conflict else 400, str(error))

    async def answer(request: Request) -> Response:
        document = await read_body(request)
        if isinstance(document, Response):
            return document
        if set(document) != _ANSWER_FIELDS:
            return _error(400, f"an answer has exactly the fields {', '.join(sorted(_ANSWER_FIELDS))}")
        if type(document["pair"]) is not int or not all(type(document[k]) is str for k in ("key", "verdict")):
            return _error(400, "pair is an integer, key and verdict are strings")
        index = document["pair"]
        if not 0 <= index < len(session.pairs):
            return _error(404, f"no pair {index}: the session has pairs 0 to {len(session.pairs) - 1}")
        try:
            return JSONResponse(session.answer(index, document["key"], document["verdict"]))
        except (AnswerRejected, AnswersFileError) as error:
            return refused(error)

    async def undo(request: Request) -> Response:
        document = await read_body(request)
        if isinstance(document, Response):
            return document
        if set(document) != {"done"} or type(document["done"]) is not int:
            return _error(400, "undo takes exactly the field done, an integer: the answers the page has seen")
        try:
            return JSONResponse(session.undo(document["done"]))
        except (AnswerRejected, AnswersFileError) as error:
            return refused(error)

    routes = [
        Route("/", guarded(index)),
        Route("/api/state", guarded(state)),
        Route("/api/frames/{pair:str}/{side:str}", guarded(episode_frames)),
        Route("/api/answer", guarded(answer), methods=["POST"]),
        Route("/api/undo", guarded(undo), methods=["POST"]),
    ]

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette):
        yield
        frames.stopping.set()  # a render under way stops at its next frame
        background.shutdown(wait=False, cancel_futures=True)

    async def http_error(request: Request, error: HTTPException) -> Response:
        # Starlette's own 404/405 as the same one-line JSON as ours
        return _error(error.status_code, f"{request.method} {request.url.path}: {error.detail}")

    middleware = [Middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts))] if allowed_hosts else []
    return Starlette(routes=routes, lifespan=lifespan, exception_handlers={HTTPException: http_error},
                     middleware=middleware)


def new_token() -> str:
    """A fresh random token (as Jupyter prints one): 32 URL-safe characters."""
    return secrets.token_urlsafe(24)

