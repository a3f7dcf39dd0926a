"""The method records: what each fingerprints, the estimators they name, and a new method
added from outside the library (docs/architecture.md, "Adding a method")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from test_train import TINY, tiny_train
from vpil_data import api, feedback
from vpil_data.imitation import objectives, registry
from vpil_data.imitation.airl import AIRLConfig
from vpil_data.imitation.cail import CAILConfig
from vpil_data.imitation.discriminator import on_demonstrations
from vpil_data.imitation.method import GAMMA_MINUS, Batch, Method
from vpil_data.imitation.noise_ranking import NoiseRankingConfig
from vpil_data.imitation.preferences import PreferenceConfig
from vpil_data.kinds import Policy, Transitions
from vpil_data.mpe import ESTIMATORS, km
from vpil_data.stages import annotate, train

pytestmark = pytest.mark.xdist_group("methods")  # one worker builds the module's fixtures, not both

# What each method reads beyond what every method has, written out here rather than read from
# the registry: a record that drops a setting it reads (its fingerprint then ignores it) fails.
READS = {
    "compiler": set(), "compiler-e": set(), "compiler-e-km": set(), "gail": set(), "gail-expert": set(),
    "bc": set(), "airl": {"airl"}, "cail": {"airl", "cail"}, "trex": {"preference"},
    "drex": {"preference", "noise_ranking"}, "ssrr": {"preference", "noise_ranking", "airl", "initial_reward"},
}
CHANGED = {  # one changed value of each optional setting
    "preference": PreferenceConfig(ensemble=5),
    "noise_ranking": NoiseRankingConfig(rollouts_per_level=7),
    "airl": AIRLConfig(state_only=True),
    "cail": CAILConfig(labelled_fraction=0.2),
}
# settings every method has: a change of each moves every method's fingerprint
SHARED = {"steps": 2048, "seed": 5, "adversarial": dataclasses.replace(TINY, policy_updates_per_round=2)}


@pytest.fixture(scope="module")
def annotation(pipeline):
    store, _, pool = pipeline
    return annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=2, name="methods-ann"), store).artifact


@pytest.fixture(scope="module")
def prerequisites(pipeline, annotation):
    """What the methods that need something first need: an alpha-estimate (by KM1, which every
    estimated-α record accepts), two AIRL runs."""
    store, _, _ = pipeline
    estimate = api.estimate_alpha(store, annotation=annotation, estimator="km1", bootstrap_resamples=0).ref
    airl_runs = [train.run(tiny_train(annotation, "airl", seed=seed, steps=512, eval_every=512,
                                      checkpoint_every=512, name=f"methods-airl-{seed}"), store).artifact.ref
                 for seed in (0, 1)]
    return estimate, airl_runs


def test_the_table_above_names_every_registered_method():
    assert set(READS) == set(registry.names())


@pytest.mark.parametrize("method", sorted(READS))
def test_a_method_fingerprints_exactly_the_settings_it_reads(pipeline, annotation, prerequisites, method):
    store, _, _ = pipeline
    estimate, airl_runs = prerequisites
    record = registry.get(method)
    base = tiny_train(annotation, method, alpha_estimate=estimate if record.alpha == "estimated" else None,
                      initial_reward=airl_runs[0] if record.starts_from else None,
                      accept_flagged_alpha=True)  # the tiny annotation's α̂ is a guess
    fingerprint = lambda config: train._plan(config, store).fingerprint  # noqa: E731
    first = fingerprint(base)
    for setting, value in [*CHANGED.items(), ("initial_reward", airl_runs[1])]:
        moved = fingerprint(dataclasses.replace(base, **{setting: value})) != first
        assert moved == (setting in READS[method]), (method, setting)
    for setting, value in SHARED.items():
        assert fingerprint(dataclasses.replace(base, **{setting: value})) != first, (method, setting)


# -- the estimators the records name ---------------------------------------------------------------


def test_each_estimator_name_runs_the_rule_it_names():
    """KM1 is the gradient rule (b) and KM2 the 1/√n rule (a), as the authors' demo names them; on
    the demo's two Gaussians (κ = 0.4) the two rules give different β̂, so a swap shows."""
    rng = np.random.default_rng(0)
    component = rng.normal([1.5, 1.5], 1.0, (400, 2))
    mixture = np.where(rng.random((400, 1)) < 0.4, rng.normal([1.5, 1.5], 1.0, (400, 2)), rng.normal(0.0, 1.0, (400, 2)))
    rules = {"km1": "gradient", "km2": "sample_size"}
    results = {name: ESTIMATORS[name](component, mixture) for name in rules}
    for name, rule in rules.items():
        assert results[name].beta == km(component, mixture, rule=rule).beta
    assert results["km1"].beta != results["km2"].beta
    assert ESTIMATORS["bbe-reference"](component[:, 0], mixture[:, 0]).beta != ESTIMATORS["bbe"](
        component[:, 0], mixture[:, 0]).beta


# -- the paper's expected counts --------------------------------------------------------------------


def test_expected_counts_round_where_the_share_is_not_whole():
    """α = 0.15, N = 100: Γ+ holds (2α − α²)N = 27.75 expert copies, printed as 28; Γ− α²N = 2.25, 2."""
    experts, others = list(range(15)), list(range(15, 100))
    plus, minus = feedback.expected_sample(experts, others, 0.15, 0.0, np.random.default_rng(0))
    assert len(plus) == len(minus) == 100
    assert sum(i < 15 for i in plus) == 28 and sum(i < 15 for i in minus) == 2


# -- a method from outside the library ---------------------------------------------------------------


def _gamma_minus(batch: Batch) -> dict[str, Transitions]:
    return {objectives.GAMMA_MINUS: batch.data.minus}


TOY = Method("toy", "a toy: GAIL that imitates Γ−, the worse side", reads=frozenset({GAMMA_MINUS}),
             build=on_demonstrations(_gamma_minus),
             objective=lambda form, alpha: objectives.gail(objectives.GAMMA_MINUS))


@pytest.fixture
def toy():
    api.register_method(TOY)
    yield TOY
    registry.unregister(TOY.name)


def test_a_method_registered_from_outside_runs_through_the_api_the_cli_and_a_sweep(pipeline, annotation, toy,
                                                                                   tmp_path):
    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli

    store, _, _ = pipeline
    assert toy in api.methods() and api.method(toy.name) is toy
    policy = api.train(store, annotation=annotation, method=toy.name, steps=512, eval_every=512, eval_episodes=2,
                       adversarial=TINY, name="toy-api")
    assert isinstance(policy, Policy) and policy.metrics.method == toy.name and policy.metrics.env_steps == 512
    assert "preference" not in policy.config and "airl" not in policy.config  # it reads no optional setting
    # the CLI's --method choices are the registry's, read when the command runs
    invoked = CliRunner().invoke(cli, ["--store", str(store.root), "train", "--annotation", annotation.ref,
                                       "--method", toy.name, "--steps", "512", "--preset", "rl-zoo-hopper",
                                       "--eval-every", "512", "--eval-episodes", "2", "--name", "toy-cli"])
    assert invoked.exit_code == 0, invoked.output
    assert Policy.resolve(store, "toy-cli").metrics.method == toy.name
    spec = tmp_path / "toy.toml"
    spec.write_text('name = "toy"\nenvs = ["Hopper-v5"]\nalphas = [0.2]\n'
                    f'methods = ["gail", "{toy.name}"]\nseeds = [0, 1]\nsteps = 4096\n')
    dry = CliRunner().invoke(cli, ["--store", str(tmp_path / "s"), "sweep", str(spec), "--dry-run"])
    assert dry.exit_code == 0, dry.output
    assert f"{toy.name} seeds=0,1" in dry.output
    assert not (tmp_path / "s").exists()


def test_a_method_name_is_registered_once():
    with pytest.raises(api.InputError, match="registered already"):
        api.register_method(dataclasses.replace(registry.get("gail")))
