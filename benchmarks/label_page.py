"""The labelling page's costs: render time per episode, and how fast the next pair opens.

    python benchmarks/label_page.py --store /work/bench/store --pool builtin-hopper-pool@1
    python benchmarks/label_page.py --store /work/bench/store --pool builtin-halfcheetah-pool@1 --no-browser

For a few episodes of each tier of the pool (longest and shortest included), render the
frames `vpil label serve` shows (default settings: 320x240, about 30 fps) into a fresh
cache, and time each render, its frames and bytes. Then start `vpil label serve` as a user
does, open it in headless Chromium (Debian's) and time what a person waits for, in two
passes: from an empty cache (the first pair renders while they wait; the later ones render
in the background while they watch each pair --watch seconds), then a second person on the
same pairs with every episode cached; and a cached fetch of one episode's frames over HTTP. Saves a screenshot of the page
(`--screenshot`, default docs/label-page.png) and writes benchmarks/results/label_page_<env>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.kinds import Pool
from vpil_data.label.frames import FrameCache, FrameSettings

RESULTS = Path(__file__).parent / "results"
DOCS = Path(__file__).parent.parent / "docs"


def render_times(store: Store, pool: Pool, per_tier: int) -> list[dict]:
    """Render ``per_tier`` episodes of each tier (its longest and shortest first) into a fresh cache."""
    episodes = pool.episodes()
    chosen = []
    for tier in sorted({row["tier"] for row in episodes}):
        rows = sorted((r for r in episodes if r["tier"] == tier), key=lambda r: r["length"])
        chosen += [rows[-1], rows[0]] + rows[1:-1][:max(0, per_tier - 2)]
    with tempfile.TemporaryDirectory() as scratch:
        cache = FrameCache(Store(scratch), pool, FrameSettings())
        results = []
        for row in chosen:
            start = time.perf_counter()
            frames = cache.get(row["id"])
            results.append({"episode": row["id"], "tier": row["tier"], "steps": row["length"],
                            "frames": len(frames.header["frames"]), "bytes": len(frames.data),
                            "render_s": frames.header["render_s"], "total_s": round(time.perf_counter() - start, 3)})
            print(f"episode {row['id']:>4} ({row['tier']}, {row['length']} steps): {results[-1]['frames']} frames, "
                  f"{len(frames.data) / 1e6:.2f} MB, {frames.header['render_s']:.2f} s", flush=True)
    return results


def browser_times(store: Store, pool: Pool, pairs: int, watch_s: float, screenshot: Path | None) -> dict:
    """Serve the page as a user would and time each pair's opening in Chromium, twice.

    The cold pass starts from an empty cache for this pool and settings (its folder is
    removed: it holds only derived frames) and watches each pair ``watch_s`` seconds before
    answering, as a person would; the cached pass, a second person on the same pairs, finds
    every episode rendered.
    """
    shutil.rmtree(FrameCache(store, pool, FrameSettings()).folder, ignore_errors=True)
    result = {"watch_s": watch_s}
    for name, watch in (("cold", watch_s), ("cached", 1.0)):
        opened, fetch = _label_pairs(store, pool, pairs, watch, screenshot if name == "cold" else None)
        result[name] = {"first_pair_s": opened[0], "next_pairs_s": opened[1:]} | fetch
    return result


def _label_pairs(store: Store, pool: Pool, pairs: int, watch_s: float, screenshot: Path | None):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    from playwright.sync_api import sync_playwright
    import httpx

    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "labels.jsonl"
        server = subprocess.Popen([sys.executable, "-m", "vpil_cli", "--store", str(store.root), "label", "serve",
                                   "--pool", pool.ref, "--annotator", "bench", "--out", str(out), "--n", str(pairs),
                                   "--seed", "0", "--port", "0"], stderr=subprocess.PIPE, text=True,
                                  env=os.environ | {"MUJOCO_GL": "egl"})
        try:
            url = next(line.split()[-1] for line in server.stderr if line.strip().startswith("open http"))
            opened = []
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1000, "height": 560})
                start = time.perf_counter()
                page.goto(url)
                for k in range(pairs):
                    page.wait_for_function(
                        "p => document.body.dataset.ready === 'true' && document.getElementById('progress').textContent === p",
                        arg=f"pair {k + 1} of {pairs}", timeout=600_000)
                    opened.append(round(time.perf_counter() - start, 3))
                    print(f"pair {k + 1} open after {opened[-1]:.2f} s", flush=True)
                    if k == 0 and screenshot is not None:
                        page.wait_for_timeout(1500)  # let the films play a little
                        page.screenshot(path=str(screenshot))
                    page.wait_for_timeout(watch_s * 1000)
                    start = time.perf_counter()
                    page.keyboard.press(" ")
                browser.close()
            token, base = url.split("token=")[1], url.split("/?")[0]
            fetches = []
            for _ in range(5):
                t = time.perf_counter()
                response = httpx.get(f"{base}/api/frames/0/left", headers={"X-Vpil-Token": token}, timeout=60)
                response.raise_for_status()
                fetches.append(time.perf_counter() - t)
        finally:
            server.send_signal(signal.SIGINT)
            server.wait(timeout=60)
    return opened, {"cached_fetch_s": round(float(np.median(fetches)), 4), "cached_fetch_bytes": len(response.content)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--pool", required=True)
    parser.add_argument("--per-tier", type=int, default=3)
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--watch", type=float, default=15.0, help="seconds a person watches each pair (cold pass)")
    parser.add_argument("--no-browser", action="store_true")
    parser.add_argument("--screenshot", type=Path, default=DOCS / "label-page.png")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    store = Store(args.store)
    pool = Pool.resolve(store, args.pool)
    result = {"pool": pool.ref, "env_id": pool.env.env_id, "settings": FrameSettings().__dict__,
              "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
              "renders": render_times(store, pool, args.per_tier)}
    renders = result["renders"]
    per_1000 = [r["render_s"] / r["steps"] * 1000 for r in renders]
    result["render_s_per_1000_steps"] = {"median": round(float(np.median(per_1000)), 2), "max": round(max(per_1000), 2)}
    if not args.no_browser:
        result["browser"] = browser_times(store, pool, args.pairs, args.watch, args.screenshot)
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"label_page_{pool.env.env_id.split('-')[0].lower()}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "renders"}, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
