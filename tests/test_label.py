"""vpil label: the answers file, the frame cache, the server's refusals, and the page in Chromium."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("starlette", reason="the label tests need the label extra (pip install 'vpil[label]')")

from starlette.testclient import TestClient  # noqa: E402

from vpil_data.artifacts import Store  # noqa: E402
from vpil_data.errors import InputError  # noqa: E402
from vpil_data.formats.labels import read_labels  # noqa: E402
from vpil_data.label.frames import FrameCache, FrameSettings, parse_header  # noqa: E402
from vpil_data.label.serve import LabelServeConfig, open_session  # noqa: E402
from vpil_data.label.server import create_app  # noqa: E402
from vpil_data.stages import collect  # noqa: E402

TOKEN = "test-token-123"
SMALL = FrameSettings(width=48, height=32, fps=10)


@pytest.fixture(scope="module")
def label_pool(pipeline):
    """The pipeline's demonstrators, 4 episodes per tier: 12 episodes, room for 6 pairs."""
    store, trained, _ = pipeline
    pool = collect.run(collect.CollectConfig(trained.ref, episodes=4, seed=9, n_envs=4, name="label-pool"), store).artifact
    return store, pool


def session_for(label_pool, out, n_pairs=5, annotator="ada", **settings):
    store, pool = label_pool
    config = LabelServeConfig(pool=pool.ref, annotator=annotator, out=str(out), n_pairs=n_pairs, seed=1, frames=SMALL,
                              **settings)
    return open_session(config, store)


def client_for(label_pool, out, **kwargs):
    session, cache = session_for(label_pool, out, **kwargs)
    return TestClient(create_app(session, cache, TOKEN, prefetch=False), headers={"X-Vpil-Token": TOKEN}), session


def answer(client, state, verdict):
    pair = state["pair"]
    return client.post("/api/answer", json={"pair": pair["index"], "key": pair["key"], "verdict": verdict})


# -- the answers file --------------------------------------------------------------------


def test_answers_are_appended_undone_and_resumed(label_pool, tmp_path):
    out = tmp_path / "labels-ada.jsonl"
    client, session = client_for(label_pool, out)
    state = client.get("/api/state").json()
    assert state["total"] == 5 and state["done"] == 0
    for verdict in ("left", "right", "tie"):
        state = answer(client, state, verdict).json()
    assert state["done"] == 3 and len(out.read_text().splitlines()) == 3
    assert client.post("/api/undo", json={"done": 2}).status_code == 409  # a stale page's undo
    state = client.post("/api/undo", json={"done": 3}).json()
    assert state["done"] == 2 and state["pair"]["index"] == 2
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["verdict"] for r in rows] == ["left", "right"]
    assert all(r["annotator"] == "ada" and r["time"].endswith("Z") for r in rows)
    assert [(r["left"], r["right"]) for r in rows] == [(p.left, p.right) for p in session.pairs[:2]]

    # a restarted server resumes at pair 3 (its undo too), and its answers follow the kept ones
    session.close()
    client, session = client_for(label_pool, out)
    state = client.get("/api/state").json()
    assert state["done"] == 2 and state["pair"]["index"] == 2
    state = client.post("/api/undo", json={"done": 2}).json()
    assert state["done"] == 1 and len(out.read_text().splitlines()) == 1
    state = answer(client, state, "right").json()
    for verdict in ("tie", "left", "right"):
        state = answer(client, state, verdict).json()
    assert state["pair"] is None and state["done"] == 5
    store, pool = label_pool
    labels = read_labels(out, [r["id"] for r in pool.episodes()])
    assert [label.verdict for label in labels] == ["left", "right", "tie", "left", "right"]


def test_a_file_for_other_pairs_or_another_person_is_not_resumed(label_pool, tmp_path):
    out = tmp_path / "labels.jsonl"
    client, _ = client_for(label_pool, out)
    answer(client, client.get("/api/state").json(), "left")
    with pytest.raises(InputError, match="made for other pairs or another person"):
        session_for(label_pool, out, annotator="grace")
    store, pool = label_pool
    with pytest.raises(InputError, match="made for other pairs or another person"):
        open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(out), n_pairs=5, seed=2, frames=SMALL),
                     store)
    out.write_bytes(out.read_bytes()[:-1])
    with pytest.raises(InputError, match="does not end with a newline"):
        session_for(label_pool, out)


def test_two_annotators_get_two_files_by_default(label_pool, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert LabelServeConfig(pool="p", annotator="Ada Lovelace").out_path.name == "labels-ada-lovelace.jsonl"
    assert LabelServeConfig(pool="p", annotator="grace").out_path != LabelServeConfig(pool="p", annotator="ada").out_path


def test_pairs_from_export_pairs_are_the_ones_shown(label_pool, tmp_path):
    store, pool = label_pool
    pairs = tmp_path / "pairs.jsonl"
    exported = subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(store.root), "annotate", "export-pairs",
                               "--pool", pool.ref, "--n", "3", "--seed", "5"], capture_output=True, text=True, check=True)
    pairs.write_text(exported.stdout)
    session, _ = open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(tmp_path / "a.jsonl"),
                                               pairs=str(pairs), frames=SMALL), store)
    assert [(p.left, p.right) for p in session.pairs] == [tuple(json.loads(r).values()) for r in exported.stdout.splitlines()]
    pairs.write_text('{"left": 0, "right": 1}\n{"left": 1, "right": 2}\n')
    with pytest.raises(InputError, match="episode 1 already used on line 1"):
        open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(tmp_path / "b.jsonl"), pairs=str(pairs)),
                     store)


# -- the server's refusals: each a 4xx with a message, nothing written ----------------------


@pytest.mark.parametrize("method, path, body, headers, status, words", [
    ("get", "/api/state", None, {"X-Vpil-Token": "wrong"}, 403, "wrong or missing token"),
    ("get", "/", None, {"X-Vpil-Token": ""}, 403, "wrong or missing token"),
    ("post", "/api/answer", "CURRENT", {"X-Vpil-Token": "x"}, 403, "token"),
    ("get", "/api/frames/5/left", None, {}, 404, "no pair 5"),
    ("get", "/api/frames/-1/left", None, {}, 404, "no pair -1"),
    ("get", "/api/frames/" + "9" * 4400 + "/left", None, {}, 404, "no pair 9999"),  # parsed after the token, bounded
    ("get", "/api/frames/0/middle", None, {}, 404, "side must be left or right"),
    ("post", "/api/answer", "CURRENT:pair=9", {}, 404, "no pair 9"),
    ("post", "/api/answer", "CURRENT:pair=1", {}, 409, "not the one being asked"),
    ("post", "/api/answer", "CURRENT:key=0123456789abcdef", {}, 409, "reload the page"),
    ("post", "/api/answer", "CURRENT+left=10000", {}, 400, "exactly the fields"),   # a forged episode id
    ("post", "/api/answer", "not json", {}, 400, "not JSON"),
    ("post", "/api/answer", [1, 2], {}, 400, "JSON object"),
    ("post", "/api/answer", "CURRENT+tier=expert", {}, 400, "exactly the fields"),
    ("post", "/api/answer", "CURRENT:verdict=better", {}, 400, "verdict must be one of left, right, tie"),
    ("post", "/api/answer", "CURRENT:pair=0.0", {}, 400, "integer"),
    ("post", "/api/answer", "x" * 5000, {}, 413, "over 4096 bytes"),
    ("post", "/api/undo", {"done": 0}, {}, 409, "nothing to undo"),
    ("post", "/api/undo", {}, {}, 400, "exactly the field done"),
    ("get", "/api/frames/0/left/../../../trajectories.h5", None, {}, 404, "Not Found"),
    ("get", "/trajectories.h5", None, {}, 404, "Not Found"),
    ("get", "/api/answer", None, {}, 405, "Method Not Allowed"),
])
def test_malformed_requests_are_refused_and_nothing_is_written(label_pool, tmp_path, method, path, body, headers,
                                                                status, words):
    out = tmp_path / "labels.jsonl"
    client, session = client_for(label_pool, out)
    pair = client.get("/api/state").json()["pair"]
    plain = {"pair": pair["index"], "key": pair["key"], "verdict": "left"}
    if body == "CURRENT":
        body = plain
    elif isinstance(body, str) and body.startswith("CURRENT+"):
        key, value = body.removeprefix("CURRENT+").split("=")
        body = plain | {key: int(value) if value.isdigit() else value}
    elif isinstance(body, str) and body.startswith("CURRENT:"):
        key, value = body.removeprefix("CURRENT:").split("=")
        body = plain | {key: float(value) if "." in value else int(value) if value.isdigit() else value}
    kwargs = {"headers": headers}
    if isinstance(body, str):
        kwargs["content"] = body.encode()
    elif body is not None:
        kwargs["json"] = body
    response = getattr(client, method)(path, **kwargs)
    assert response.status_code == status, response.text
    assert words in response.json()["error"]
    assert out.read_bytes() == b""
    assert client.get("/api/state").json()["done"] == 0


def test_one_answers_file_one_session_and_no_edits_behind_its_back(label_pool, tmp_path):
    out = tmp_path / "labels.jsonl"
    client, session = client_for(label_pool, out)
    with pytest.raises(InputError, match="being written by another vpil label serve"):
        session_for(label_pool, out)
    state = answer(client, client.get("/api/state").json(), "left").json()
    with open(out, "a") as stream:  # someone edits the file while the server runs
        stream.write("\n")
    response = answer(client, state, "right")
    assert response.status_code == 409 and "changed on disk" in response.json()["error"]
    assert client.post("/api/undo", json={"done": 1}).status_code == 409
    session.close()
    assert len(session_for(label_pool, out)[0].pairs) == 5  # released: a new server may resume it


def test_a_short_token_and_an_unwritable_cache_are_refused_before_serving(label_pool, tmp_path):
    with pytest.raises(InputError, match="--token must be 16 to 200"):
        session_for(label_pool, tmp_path / "a.jsonl", token="a")
    store, pool = label_pool
    blocked = Store(tmp_path / "file" / "store")  # a store whose folder cannot be made, as a read-only one
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError):
        open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(tmp_path / "b.jsonl"), n_pairs=2,
                                      frames=SMALL), blocked)
    assert not (tmp_path / "b.jsonl").exists()


def test_a_page_served_beyond_this_machine_is_said_to_be(label_pool):
    from vpil_data.label.serve import exposure

    store, pool = label_pool
    for host in ("0.0.0.0", "::", "192.0.2.7"):
        warning = exposure(LabelServeConfig(pool=pool.ref, annotator="ada", host=host), 8765)
        assert warning and f"listens on {host}:8765" in warning and "--host 127.0.0.1" in warning
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert exposure(LabelServeConfig(pool=pool.ref, annotator="ada", host=host), 8765) is None


def test_on_loopback_the_page_answers_only_requests_addressed_to_this_machine(label_pool, tmp_path):
    session, cache = session_for(label_pool, tmp_path / "labels.jsonl")
    app = create_app(session, cache, TOKEN, prefetch=False, allowed_hosts=["127.0.0.1", "localhost", "::1"])
    local = TestClient(app, base_url="http://127.0.0.1:8765", headers={"X-Vpil-Token": TOKEN})
    assert local.get("/api/state").status_code == 200
    rebound = TestClient(app, base_url="http://evil.example:8765", headers={"X-Vpil-Token": TOKEN})
    assert rebound.get("/api/state").status_code == 400  # a name that resolves here is not this machine's
    session.close()


def test_a_request_without_the_token_is_refused_before_its_path_is_read(label_pool, tmp_path):
    client, session = client_for(label_pool, tmp_path / "labels.jsonl")
    client.headers.pop("x-vpil-token", None)
    for path in ("/api/frames/" + "4" * 4400 + "/left", "/api/frames/0/left", "/api/state"):
        response = client.get(path)
        assert response.status_code == 403 and "token" in response.json()["error"], path
    session.close()


def test_an_answers_file_replaced_by_rename_is_noticed_and_no_answer_is_lost(label_pool, tmp_path):
    out = tmp_path / "labels-ada.jsonl"
    client, session = client_for(label_pool, out)
    state = answer(client, client.get("/api/state").json(), "left").json()
    state = answer(client, state, "right").json()
    copy = tmp_path / "t"
    copy.write_bytes(out.read_bytes())
    os.replace(copy, out)  # as editors and sync tools save: a new file under the old name
    response = answer(client, state, "tie")
    assert response.status_code == 409 and "changed on disk" in response.json()["error"]
    assert len(out.read_text().splitlines()) == 2  # what was acknowledged is what the file holds
    assert client.post("/api/undo", json={"done": 2}).status_code == 409
    session.close()


def test_the_page_never_learns_episode_ids_or_tiers(label_pool, tmp_path):
    client, session = client_for(label_pool, tmp_path / "labels.jsonl")
    state = client.get("/api/state").json()
    assert set(state) == {"annotator", "total", "done", "pair"} and set(state["pair"]) == {"index", "key"}
    header = parse_header_loosely(client.get("/api/frames/0/left").content)
    assert set(header) == {"dt", "stride", "width", "height", "steps", "frames", "key", "side"}
    assert header["key"] == state["pair"]["key"] and header["side"] == "left"
    page = client.get("/").text.lower()
    assert "expert" not in page and "tier" not in page
    ids = {str(session.pairs[0].left), str(session.pairs[0].right)}
    assert not ids & set(json.dumps(state).replace(",", " ").replace(":", " ").split())
    # the page's key names this session's pair; another session's page cannot answer with it
    other, _ = client_for(label_pool, tmp_path / "other.jsonl")
    assert other.get("/api/state").json()["pair"]["key"] != state["pair"]["key"]


def parse_header_loosely(data: bytes) -> dict:
    """The page's header, which holds a subset of the cached file's (not its schema's)."""
    import struct

    (length,) = struct.unpack("<I", data[8:12])
    return json.loads(data[12:12 + length])


def test_unanswered_pairs_are_rendered_ahead_in_order(label_pool, tmp_path):
    session, cache = session_for(label_pool, tmp_path / "labels.jsonl", n_pairs=2)
    client = TestClient(create_app(session, cache, TOKEN, prefetch=True), headers={"X-Vpil-Token": TOKEN})
    client.get("/api/state")
    deadline = time.monotonic() + 120
    episodes = [e for pair in session.pairs for e in (pair.left, pair.right)]
    while not all(cache.path(e).exists() for e in episodes):
        assert time.monotonic() < deadline, "the pairs were not rendered ahead"
        time.sleep(0.1)


# -- rendered frames ------------------------------------------------------------------------


def test_frames_are_rendered_once_and_read_from_the_cache(label_pool, tmp_path):
    store, pool = label_pool
    cache = FrameCache(store, pool, SMALL)
    episode = pool.episodes()[0]
    frames = cache.get(episode["id"])
    header = frames.header
    assert header["episode"] == episode["id"] and header["pool"] == pool.ref and header["width"] == 48
    assert header["steps"][0] == 0 and header["steps"][-1] == episode["length"]
    assert header["stride"] == SMALL.stride(header["dt"]) and all(j[:2] == b"\xff\xd8" for j in frames.jpegs)
    path = cache.path(episode["id"])
    written = path.stat().st_mtime_ns
    again = FrameCache(store, pool, SMALL).get(episode["id"])  # a new server: nothing rendered again
    assert again.data == frames.data and path.stat().st_mtime_ns == written
    # another size is another cache entry; a damaged file is rendered again
    assert FrameCache(store, pool, FrameSettings(width=64, height=32, fps=10)).path(episode["id"]) != path
    path.write_bytes(frames.data[:-10])
    assert FrameCache(store, pool, SMALL).get(episode["id"]).jpegs == frames.jpegs
    assert path.stat().st_size == len(frames.data) - len(str(header["render_s"])) + len(str(parse_header(path.read_bytes())["render_s"]))


def test_inputs_are_checked_before_anything_is_served(label_pool, tmp_path):
    store, pool = label_pool
    with pytest.raises(InputError, match="inside the store"):
        open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(store.root / "x.jsonl"), n_pairs=5), store)
    with pytest.raises(InputError, match="--annotator"):
        open_session(LabelServeConfig(pool=pool.ref, annotator="  ", out=str(tmp_path / "x.jsonl"), n_pairs=5), store)
    with pytest.raises(InputError, match="--size"):
        open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(tmp_path / "x.jsonl"),
                                      n_pairs=5, frames=FrameSettings(width=4, height=4)), store)
    with pytest.raises(InputError, match="the pool has 12"):
        open_session(LabelServeConfig(pool=pool.ref, annotator="ada", out=str(tmp_path / "x.jsonl"), n_pairs=7), store)


def test_bad_input_on_the_command_line_is_one_line_and_status_2(label_pool, tmp_path):
    store, pool = label_pool
    result = subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(store.root), "label", "serve",
                             "--pool", "no-such-pool@1", "--annotator", "ada", "--out", str(tmp_path / "a.jsonl")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / "a.jsonl").exists()


def test_a_required_option_left_out_is_named_not_a_traceback(label_pool, tmp_path):
    from click.testing import CliRunner

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli

    store, pool = label_pool
    for command in (["label", "serve", "--pool", pool.ref], ["train", "--method", "gail"],
                    ["estimate-alpha", "--estimator", "bbe"]):
        result = CliRunner().invoke(cli, ["--store", str(store.root), *command])
        assert result.exit_code == 2 and "Missing option" in result.output, (command, result.output)
        assert "Traceback" not in result.output and "AttributeError" not in result.output
    shown = CliRunner().invoke(cli, ["label", "serve", "--help"]).output
    assert "DEFAULT_PAIRS" not in shown and "default 50" in shown  # the value, not the constant's name


# -- the page in a real browser ---------------------------------------------------------------


def test_a_person_labels_five_pairs_in_chromium(label_pool, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("the browser test needs Debian's chromium (scripts/setup.sh test installs it where apt can)")
    sync_api = pytest.importorskip("playwright.sync_api")
    store, pool = label_pool
    out = tmp_path / "labels-ada.jsonl"
    server = subprocess.Popen(
        [sys.executable, "-m", "vpil_cli", "--store", str(store.root), "label", "serve", "--pool", pool.ref,
         "--annotator", "ada", "--out", str(out), "--n", "5", "--seed", "1", "--port", "0", "--size", "64x48"],
        stderr=subprocess.PIPE, text=True, env=os.environ | {"MUJOCO_GL": "egl"})
    try:
        url = None
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = server.stderr.readline()
            assert line or server.poll() is None, "the server stopped before printing its URL"
            if line.strip().startswith("open http"):
                url = line.split()[-1]
        assert url is not None and "token=" in url
        with sync_api.sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
            page = browser.new_page()

            def ready(progress):  # the pair is shown and both films are loaded
                page.wait_for_function(
                    "p => document.body.dataset.ready === 'true' && document.getElementById('progress').textContent === p",
                    arg=progress, timeout=60_000)

            page.goto(url)
            ready("pair 1 of 5")
            page.click("#answer-left")
            ready("pair 2 of 5")
            page.keyboard.press("ArrowRight")
            ready("pair 3 of 5")
            page.keyboard.press(" ")
            ready("pair 4 of 5")
            page.reload()                       # a reloaded page resumes where the person stopped
            ready("pair 4 of 5")
            page.keyboard.press("u")            # undo the "can't tell" on pair 3
            ready("pair 3 of 5")
            page.click("#answer-right")
            ready("pair 4 of 5")
            page.click("#play")                 # paused: the answer keys still work
            assert page.text_content("#play") == "Play"
            page.select_option("#speed", "2")
            page.keyboard.press("ArrowLeft")
            ready("pair 5 of 5")
            page.click("#answer-tie")
            page.wait_for_selector("body[data-ready='done']")
            assert "All 5 pairs answered" in page.text_content("#done")
            page.screenshot(path=str(tmp_path / "page.png"))
            browser.close()
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=30)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["verdict"] for r in rows] == ["left", "right", "right", "left", "tie"]
    assert all(r["annotator"] == "ada" for r in rows)
    # and annotate builds Γ± from the file
    annotated = subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(store.root), "annotate", "--pool",
                                pool.ref, "--labels", str(out)], capture_output=True, text=True, timeout=300)
    assert annotated.returncode == 0, annotated.stderr
    shown = subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(store.root), "show",
                            f"annotation/{annotated.stdout.strip().splitlines()[-1]}", "--json"],
                           capture_output=True, text=True, check=True)
    metrics = json.loads(shown.stdout)["metrics"]
    assert metrics["source"] == "human" and (metrics["pairs"], metrics["decided_pairs"], metrics["tied_pairs"]) == (5, 4, 1)
    assert metrics["gamma_plus"] == metrics["gamma_minus"] == 5  # each pair sends one episode to each side
