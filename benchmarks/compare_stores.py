"""Two stores made by the same commands, compared artifact by artifact: what a refactor changed.

Pairs artifacts by kind and by name with the default-name suffixes removed (so a store made
before the kind suffixes pairs with one made after), then reports per pair the metrics that
differ (wall times left out), the data files whose sha256 differs, and the config keys that
differ. Used to check that a fixed-seed ``vpil demo`` is unchanged by a change of structure:

    vpil --store /tmp/before demo   # on the old commit
    vpil --store /tmp/after demo    # on the new one
    .venv/bin/python benchmarks/compare_stores.py /tmp/before /tmp/after
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vpil_data.kinds import CLASSES

TIMINGS = {"wall_time_s", "train_wall_time_s", "train_steps_per_s", "collect_wall_time_s", "collect_steps_per_s"}


def manifests(root: Path) -> dict[tuple[str, str, int], dict]:
    out = {}
    for path in sorted(root.glob("*/*/*/manifest.json")):
        manifest = json.loads(path.read_text())
        name = manifest["name"]
        for kind in CLASSES.values():
            if kind.SUFFIX:
                name = name.removesuffix(kind.SUFFIX)
        out[(manifest["kind"], name, manifest["version"])] = manifest
    return out


def differences(before: dict, after: dict) -> dict[str, list[str]]:
    def changed(a: dict, b: dict, ignore=frozenset()) -> list[str]:
        return sorted(k for k in set(a) | set(b) if k not in ignore and a.get(k) != b.get(k))

    sha = lambda m: {f: r["sha256"] for f, r in m["files"].items()}  # noqa: E731
    return {"metrics": changed(before["metrics"], after["metrics"], TIMINGS),
            "files": changed(sha(before), sha(after)), "config": changed(before["config"], after["config"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    args = parser.parse_args()
    before, after = manifests(args.before), manifests(args.after)
    for key in sorted(set(before) ^ set(after)):
        print(f"only in {'before' if key in before else 'after'}: {key}")
    for key in sorted(set(before) & set(after)):
        found = differences(before[key], after[key])
        print(f"{key[0]:<14} {key[1]}@{key[2]}: " + "; ".join(f"{k} differ: {', '.join(v)}" for k, v in found.items() if v)
              if any(found.values()) else f"{key[0]:<14} {key[1]}@{key[2]}: identical")


if __name__ == "__main__":
    main()
