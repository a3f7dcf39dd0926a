"""The demonstrators that ship with vpil: intact, loadable, as good as recorded, usable by ref."""

import pytest

from vpil_data import builtin
from vpil_data.artifacts import Store
from vpil_data.kinds import EXPERT, Demonstrators
from vpil_data.rl.rollout import evaluate

PAPER_TABLE_1_EXPERT = {"Hopper-v5": 3500, "Walker2d-v5": 3200, "HalfCheetah-v5": 1600, "Swimmer-v5": 100}
"""The issue's targets: at least the paper's Table-1 expert returns (rounded down)."""
SHIPPED = sorted(p.name for p in (builtin.ROOT / "demonstrators").glob(f"{builtin.PREFIX}*"))


@pytest.fixture(scope="module")
def empty_store(tmp_path_factory):
    return Store(tmp_path_factory.mktemp("builtin") / "store")


def test_what_ships_is_one_artifact_per_paper_env():
    envs = [Demonstrators.resolve(Store("/nonexistent"), name).config["env_id"] for name in SHIPPED]
    assert sorted(envs) == sorted(PAPER_TABLE_1_EXPERT)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_demonstrators_are_intact_and_as_good_as_the_paper(empty_store, name):
    artifact = Demonstrators.resolve(empty_store, name)
    assert artifact.path.is_relative_to(builtin.ROOT)  # read from the package, not copied
    assert empty_store.verify(artifact) == []  # every file's hash, the fingerprint
    assert artifact.manifest["command"].startswith("vpil ") and artifact.config["algo"]
    tiers = {t["tier"]: t for t in artifact.tiers()}
    expert = tiers[EXPERT]
    assert expert["episodes"] >= 50
    assert expert["return_mean"] >= PAPER_TABLE_1_EXPERT[artifact.config["env_id"]]
    assert expert["return_std"] <= expert["return_mean"] / 10
    means = [tiers[t]["return_mean"] for t in sorted(tiers) if t != EXPERT] + [expert["return_mean"]]
    assert means == sorted(means)  # non-expert-1 < non-expert-2 < expert


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_tiers_reevaluate_within_their_recorded_spread(empty_store, name):
    artifact = Demonstrators.resolve(empty_store, name)
    deterministic = artifact.config["deterministic"]
    for k, tier in enumerate(artifact.tiers()):
        returns, _ = evaluate(artifact.policy(tier["tier"]), artifact.env, [1000 + k, 2000 + k, 3000 + k],
                              deterministic=deterministic, action_seed=k)
        slack = max(3 * tier["return_std"], 0.02 * abs(tier["return_mean"]))
        assert tier["return_min"] - slack <= returns.min() and returns.max() <= tier["return_max"] + slack, tier["tier"]
        assert abs(returns.mean() - tier["return_mean"]) <= slack, tier["tier"]


def test_builtin_refs_resolve_in_any_store(tmp_path):
    store = Store(tmp_path / "store")
    short = SHIPPED[0].removeprefix(builtin.PREFIX)
    assert Demonstrators.resolve(store, f"builtin/{short}") == Demonstrators.resolve(store, SHIPPED[0])
    assert Demonstrators.resolve(store, f"builtin/{short}@1").version == 1
    listed = store.list("demonstrators", shipped=True)
    assert set(SHIPPED) <= {a.name for a in listed}
    assert all(a.path.is_relative_to(builtin.ROOT) for a in listed if a.name in SHIPPED)
    assert store.list() == []  # the store's own listing (vpil ls) shows only what it holds


@pytest.mark.slow
def test_a_pool_collected_from_a_builtin_ref_records_it_and_verifies(tmp_path):
    from vpil_data import api

    store = Store(tmp_path / "store")
    short = SHIPPED[0].removeprefix(builtin.PREFIX)
    pool = api.collect(store, demonstrators=f"builtin/{short}", episodes=2, seed=0)
    assert pool.manifest["inputs"][0]["ref"] == f"{SHIPPED[0]}@1"
    assert pool.demonstrators().path.is_relative_to(builtin.ROOT)
    assert store.verify(pool) == []  # deep: down to the shipped artifact
    assert not (store.root / "demonstrators").exists()  # nothing was copied into the store


def test_the_cli_lists_the_shipped_demonstrators_and_collects_from_one(tmp_path):
    from test_cli import in_process

    from vpil_data.report.tables import table1

    listed = in_process(tmp_path / "store", "demonstrators", "list")
    assert listed.returncode == 0 and "Table 1" in listed.stdout, listed.stderr
    rows = table1(Store(tmp_path / "store").list("demonstrators", shipped=True)).rows
    assert sorted(row[0] for row in rows) == sorted(f"builtin/{n.removeprefix(builtin.PREFIX)}@1" for n in SHIPPED)
    collected = in_process(tmp_path / "store", "collect", "--demonstrators", "builtin/hopper", "--episodes", "1")
    assert collected.returncode == 0, collected.stderr
    pool = collected.stdout.strip().splitlines()[-1]
    lineage = in_process(tmp_path / "store", "lineage", pool)
    assert "builtin-hopper@1" in lineage.stdout
    assert in_process(tmp_path / "store", "ls").stdout.count("builtin-hopper@1") == 1  # the pool's input, not a copy


ROOT = builtin.ROOT.parents[1]


def test_setup_pins_the_physics_the_shipped_demonstrators_were_measured_with():
    pins = dict(line.split("==") for line in (ROOT / "scripts" / "constraints.txt").read_text().splitlines()
                if "==" in line and not line.startswith("#"))
    assert "-c scripts/constraints.txt" in (ROOT / "scripts" / "setup.sh").read_text()
    for artifact in Store(ROOT / "no-store").list("demonstrators", shipped=True):
        measured = Demonstrators.of(artifact).measured_with
        for package in ("mujoco", "gymnasium"):
            assert pins[package] == measured[package], (artifact.ref, package)


def test_demonstrators_list_says_what_each_was_measured_with_and_warns_on_other_physics(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli
    from vpil_data.envs import spec

    measured = Demonstrators.resolve(Store(tmp_path), "builtin/hopper").measured_with["mujoco"]
    monkeypatch.setattr(spec, "environment_versions", lambda: {"mujoco": measured, "gymnasium": "1.4.0"})
    same = CliRunner().invoke(cli, ["--store", str(tmp_path), "demonstrators", "list"])
    assert same.exit_code == 0 and f"builtin/hopper@1: measured with mujoco {measured}" in same.output
    assert "warning" not in same.output
    monkeypatch.setattr(spec, "environment_versions", lambda: {"mujoco": "9.9.9", "gymnasium": "1.4.0"})
    other = CliRunner().invoke(cli, ["--store", str(tmp_path), "demonstrators", "list"])
    assert f"warning: builtin/hopper@1 was measured with mujoco {measured}; this machine runs mujoco 9.9.9" in other.output


def test_every_folder_of_code_or_data_is_a_listed_package():
    """What setuptools would warn of at build time ("Package would be ignored"): an importable
    folder under vpil_data that pyproject.toml does not list."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {".".join(p.relative_to(ROOT).parts) for p in (ROOT / "vpil_data").rglob("*")
               if p.is_dir() and p.name.isidentifier() and p.name != "__pycache__"
               and all(part.isidentifier() for part in p.relative_to(ROOT).parts) and any(p.iterdir())}
    assert folders <= listed, folders - listed
