"""Stage 5: the discriminator objectives, the adversarial loop, BC, evaluation, resume."""

import io
import shutil

import numpy as np
import pytest
import torch

from conftest import TINY_PPO, discriminator_trainer
from test_cli import assert_bad_input, in_process
from vpil_data import api
from vpil_data.artifacts import Store
from vpil_data.envs import replay
from vpil_data.formats import mcap_log
from vpil_data.errors import InputError
from vpil_data.formats.tables import read_table, rows
from vpil_data.imitation import objectives, registry
from vpil_data.imitation.method import MethodData
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.mpe.classifier import ClassifierConfig
from vpil_data.rl import ppo
from vpil_data.stages import annotate, estimate_alpha, evaluate, train
from vpil_data.kinds.annotation import TRUTH_FILE
from vpil_data.kinds import Reference
from vpil_data.kinds import Pool
from vpil_data.kinds import Demonstrators
from vpil_data.kinds import Annotation

TINY = AdversarialConfig(ppo=ppo.preset("default", **TINY_PPO))


def tiny_train(annotation, method="compiler", **overrides):
    settings = dict(steps=1024, eval_every=512, eval_episodes=2, checkpoint_every=512, adversarial=TINY)
    settings.update(overrides)
    return train.TrainConfig(annotation.ref, method, **settings)


@pytest.fixture(scope="module")
def annotation(pipeline):
    store, _, pool = pipeline
    return annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=2, name="train-ann"), store).artifact


# -- objectives ---------------------------------------------------------------------------------


def test_objective_weights_and_rewards():
    terms = {t.source: (t.label, t.weight) for t in objectives.compiler(0.2).terms}
    assert terms == {"gamma_plus": (1.0, 1.2), "policy": (0.0, 0.4), "gamma_minus": (0.0, 0.8)}
    z = torch.tensor([-3.0, 0.0, 3.0])
    d = 1 - torch.sigmoid(z)  # the paper's D
    assert torch.allclose(objectives.REWARDS["neg-log-d"](z), -torch.log(d))
    assert torch.allclose(objectives.REWARDS["logit"](z), torch.log((1 - d) / d))
    with pytest.raises(InputError, match=r"\(0, 1\]"):
        objectives.compiler(0.0)


# -- the stage ----------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["compiler", "gail", "gail-expert", "airl", "cail", "bc"])
def test_every_method_writes_a_policy(pipeline, annotation, method):
    store, _, _ = pipeline
    art = train.run(tiny_train(annotation, method), store).artifact
    m = art.manifest["metrics"]
    assert {"policy.pt", "curve.parquet", "training_episodes.parquet", "learning_curve.png", "evaluation.json"} \
        <= set(art.manifest["files"])
    assert m["env_steps"] == (0 if method == "bc" else 1024)
    # every return is normalised against the expert tier measured in the same action mode
    for key, expert in (("final", "expert_return_deterministic"), ("final_stochastic", "expert_return_stochastic")):
        assert m[f"{key}_normalised_return"] == pytest.approx(
            (m[f"{key}_return_mean"] - m["random_return"]) / (m[expert] - m["random_return"]))
    assert m["expert_return_deterministic"] != m["expert_return_stochastic"]
    if method != "bc":  # the summary is the mean of the last 100 logged training episodes
        episodes = rows(read_table(art.file("training_episodes.parquet"), "training-episodes"))
        returns = [row["return"] for row in episodes]
        assert returns and m["train_return_last100"] == pytest.approx(np.mean(returns[-100:]))
    # the evaluation re-runs to the same numbers on the same seeds
    again = evaluate.run(art.ref, store, episodes=2)
    assert again.mean == pytest.approx(m["final_return_mean"])


def test_training_is_reproducible(pipeline, annotation):
    store, _, _ = pipeline
    config = tiny_train(annotation, "gail", name="repro")
    first = train.run(config, store).artifact
    second = train.run(config, store, force=True).artifact
    assert first.version != second.version
    for name in ("policy.pt", "curve.parquet", "training_episodes.parquet"):
        assert first.manifest["files"][name]["sha256"] == second.manifest["files"][name]["sha256"]


def test_compiler_e_never_reads_the_truth(pipeline, annotation, tmp_path):
    store, _, _ = pipeline
    estimate = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(
        annotation.ref, iterations=1, classifier=ClassifierConfig(hidden=(16,), max_epochs=2)), store).artifact
    config = tiny_train(annotation, "compiler-e", alpha_estimate=estimate.ref)
    art = train.run(config, store).artifact
    assert art.metrics.alpha == estimate.metrics.alpha
    assert estimate.ref in [i["ref"] for i in art.manifest["inputs"]]
    # the policy records which estimate-alpha setting made its α̂, and how sure that was
    assert art.metrics.alpha_protocol == "measured"
    assert art.metrics.alpha_interval == estimate.metrics.alpha_interval
    assert art.metrics.alpha_flags == estimate.metrics.flags
    copy = Store(tmp_path / "copy")
    shutil.copytree(store.root, copy.root)
    (copy.resolve(f"annotation/{annotation.ref}").path / TRUTH_FILE).unlink()
    blind = train.run(config, copy, force=True).artifact
    assert blind.manifest["files"]["policy.pt"]["sha256"] == art.manifest["files"]["policy.pt"]["sha256"]


def test_compiler_e_refuses_a_guessed_alpha_unless_told(pipeline, monkeypatch):
    """An estimate that calls itself a guess (here: no pair decided, α̂ clipped) is refused with one
    line naming its flags, exit 2; --accept-flagged-alpha trains on it and leaves no trace in
    the config, since it changes whether a run starts, not what it computes."""
    store, _, pool = pipeline
    tied = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=1, name="all-tied"), store).artifact
    assert Annotation.of(tied).metrics.decided_pairs == 0
    estimate = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(tied.ref), store).artifact
    assert estimate.is_guess and estimate.metrics.clipped
    with pytest.raises(InputError, match=r"will not train on alpha-estimate .* is a guess \(no pair was decided"):
        train.run(tiny_train(tied, "compiler-e", alpha_estimate=estimate.ref), store)
    assert_bad_input(in_process(store.root, "train", "--annotation", tied.ref, "--method", "compiler-e", "--alpha-estimate",
                          estimate.ref, "--steps", "512"), "--accept-flagged-alpha")
    accepted = train.run(tiny_train(tied, "compiler-e", alpha_estimate=estimate.ref, accept_flagged_alpha=True),
                         store).artifact
    assert accepted.metrics.alpha == estimate.metrics.alpha and accepted.metrics.alpha_flags == estimate.flags
    assert "accept_flagged_alpha" not in accepted.manifest["config"]
    from rich.console import Console

    from vpil_cli import commands

    printed = io.StringIO()
    monkeypatch.setattr(commands, "err", Console(file=printed, width=400))
    commands._report_alpha(accepted)  # what vpil train prints of the α̂ it trained on: the flags, then what they cost
    assert "warning: no pair was decided" in printed.getvalue() and "note: what an α̂ error costs" in printed.getvalue()


def test_gail_expert_learns_from_the_pools_expert_tier(pipeline, annotation):
    """The skyline's demonstrations: as many expert-tier episodes of the pool as Γ+ has
    trajectories (not only the experts inside Γ±), drawn by the seed."""
    store, _, pool = pipeline
    n_plus = len(Annotation.of(annotation).gamma_episodes()[0])
    tiers = {e["id"]: e["tier"] for e in rows(read_table(pool.file("episodes.parquet"), "episodes"))}
    skyline = registry.get("gail-expert")
    data = MethodData(Annotation.of(annotation), skyline.reads, skyline.name)
    drawn = data.expert_episodes(n_plus, seed=0)
    assert len(np.unique(drawn.trajectories)) == n_plus
    assert {tiers[i] for i in drawn.episode_ids.tolist()} == {"expert"}
    assert not np.array_equal(np.unique(data.expert_episodes(n_plus, seed=1).episode_ids), np.unique(drawn.episode_ids))
    # a method that has not declared the expert tier cannot read it
    with pytest.raises(InputError, match="expert_tier"):
        MethodData(Annotation.of(annotation), registry.get("gail").reads, "gail").expert_episodes(n_plus, seed=0)
    art = train.run(tiny_train(annotation, "gail-expert"), store).artifact
    assert art.metrics.extra["demonstration_trajectories"] == {"expert": n_plus}
    assert art.metrics.discriminator_sampling == "transition"


class Killed(Exception):
    pass


def kill_at(steps):
    """A progress callback that kills the run in the round that reaches ``steps``."""

    def progress(task, completed, total, **fields):
        if task == "train" and completed >= steps:
            raise Killed

    return progress


def test_resume_continues_a_killed_run(pipeline, annotation):
    store, _, _ = pipeline
    config = tiny_train(annotation, "compiler", steps=2048, name="resumed")
    with pytest.raises(Killed):
        train.run(config, store, progress=kill_at(1536))
    assert store.list("policy") == [a for a in store.list("policy") if a.name != "resumed"]  # nothing committed
    seen = []
    art = train.run(config, store, resume=True,
                    progress=lambda task, completed, total, **f: seen.append(completed)).artifact
    assert art.metrics.env_steps == 2048
    # killed in the round that reached 1,536, before its checkpoint: it goes on from 1,024
    assert [s for s in seen] == [1536, 2048]
    curve_steps = [row["step"] for row in rows(read_table(art.file("curve.parquet"), "learning-curve"))]
    assert curve_steps == sorted(set(curve_steps)) and curve_steps[-1] == 2048
    with pytest.raises(InputError, match="no checkpoint"):  # the finished run cleaned up after itself
        train.run(config, store, resume=True)
    assert not train._plan(config, store).checkpoint.parent.exists()  # its .runs/ folder too


def test_resume_from_a_checkpoint_of_another_config(pipeline, annotation):
    store, _, _ = pipeline
    config = tiny_train(annotation, "compiler", steps=2048, name="other-config")
    with pytest.raises(Killed):
        train.run(config, store, progress=kill_at(1536))
    path = train._plan(config, store).checkpoint
    assert path.is_file()
    with pytest.raises(InputError, match="another config"):
        train.run(tiny_train(annotation, "compiler", steps=4096, name="other-config"), store, resume_from=path)


def _without(key):
    return lambda payload: payload.pop(key)


def _set(path, value):
    def edit(payload):
        *parents, last = path
        for key in parents:
            payload = payload[key]
        payload[last] = value
    return edit


@pytest.mark.parametrize("edit, words", [
    (_without("curve"), "learning curve"),
    (_set(["curve"], "garbage"), "learning curve"),
    (_set(["curve"], [{"step": "x"}]), "learning curve"),
    (_set(["trainer", "learner", "steps"], 10**9), "outside this config's 2048"),
    (_set(["wall_time_s"], float("nan")), "wall time"),
    (_without("trainer"), "no trainer state"),
    (lambda payload: payload["trainer"]["learner"].pop("rng"), "checkpoint to resume is damaged"),
])
def test_a_hand_edited_checkpoint_is_refused_in_one_line(pipeline, annotation, edit, words):
    import torch

    store, _, _ = pipeline
    config = tiny_train(annotation, "compiler", steps=2048, name="edited")
    path = train._plan(config, store).checkpoint
    if not path.is_file():
        with pytest.raises(Killed):
            train.run(config, store, progress=kill_at(1536))
    payload = torch.load(path, weights_only=True)
    edit(payload)
    edited = path.with_name("edited.pt")
    torch.save(payload, edited)
    with pytest.raises(InputError, match=words):
        train.run(config, store, resume_from=edited)
    assert not [a for a in store.list("policy") if a.name == "edited"]  # nothing committed


@pytest.mark.parametrize("overrides, message", [
    ({"alpha": 1.5}, r"\(0, 1\]"),
    ({"alpha": 0.0}, r"\(0, 1\]"),
    ({"env_id": "Hopper-v5"}, "not of --env Hopper-v5"),
    ({"method": "magic"}, "unknown method"),
    ({"method": "gail", "objective": "reference"}, "compiler"),
])
def test_bad_input(pipeline, annotation, overrides, message):
    store, _, _ = pipeline
    settings = {"method": "compiler", **overrides}
    with pytest.raises(InputError, match=message):
        train.run(tiny_train(annotation, **settings), store)


def test_alpha_estimate_of_another_annotation(pipeline, annotation):
    store, _, pool = pipeline
    other = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=9, name="other-ann"), store).artifact
    estimate = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(
        other.ref, iterations=1, classifier=ClassifierConfig(hidden=(16,), max_epochs=2)), store).artifact
    with pytest.raises(InputError, match="made from annotation"):
        train.run(tiny_train(annotation, "compiler-e", alpha_estimate=estimate.ref), store)


def test_cli_train_evaluate_and_bad_input(pipeline, annotation, tmp_path, monkeypatch):
    store, _, _ = pipeline
    result = in_process(store.root, "train", "--annotation", annotation.ref, "--method", "bc", "--eval-episodes", "2",
                  "--name", "cli-bc")
    assert result.returncode == 0, result.stderr
    assert "cli-bc@1" in result.stdout.strip().splitlines()[-1] and "normalised" in result.stderr
    log = tmp_path / "eval.mcap"
    shown = in_process(store.root, "evaluate", "cli-bc", "--episodes", "2", "--mcap", str(log))
    assert shown.returncode == 0, shown.stderr
    assert log.is_file() and "deterministic" in shown.stdout
    inspected = in_process(store.root, "inspect", str(log))
    episode_channel = next(line for line in inspected.stdout.splitlines() if "/episode" in line)
    assert inspected.returncode == 0 and "2 msgs" in episode_channel
    assert_bad_input(in_process(store.root, "evaluate", "cli-bc", "--mcap", str(log)), "already exists")
    drawn = tmp_path / "drawn.mcap"
    shown = in_process(store.root, "evaluate", "cli-bc", "--episodes", "1", "--mcap", str(drawn), "--mcap-poses",
                 "--mcap-frames", "--mcap-frame-width", "64", "--mcap-frame-height", "48")
    assert shown.returncode == 0, shown.stderr
    steps = mcap_log.read_episode(drawn, 0).length
    counts = {c["topic"]: (c["schema"], c["messages"]) for c in mcap_log.summarise(drawn)["channels"]}
    # InvertedPendulum: bodies cart and pole; 25 steps a second, so a frame every step
    assert counts["/tf"] == ("foxglove.FrameTransform", 2 * (steps + 1))
    assert counts["/camera"] == ("foxglove.CompressedImage", steps + 1)
    # an env that cannot be replayed is refused before the rollouts, and nothing is written
    monkeypatch.delitem(replay._EXCLUDED_POSITIONS, "InvertedPendulumEnv")
    monkeypatch.setattr(evaluate, "run_episodes", lambda *a, **k: pytest.fail("rolled out before refusing"))
    with pytest.raises(InputError, match="cannot replay InvertedPendulum-v5 episodes"):
        api.evaluate(store, "cli-bc", mcap=tmp_path / "refused.mcap", mcap_scene=api.McapScene(poses=True))
    assert not (tmp_path / "refused.mcap").exists()
    assert_bad_input(in_process(store.root, "train", "--annotation", annotation.ref, "--method", "compiler",
                          "--alpha", "2"), "(0, 1]")
    assert_bad_input(in_process(store.root, "train", "--annotation", annotation.ref, "--method", "gail",
                          "--env", "Walker2d-v5"), "Walker2d-v5")


def test_demo_outcome_table(pipeline, annotation):
    from vpil_data import demo

    store, trained, _ = pipeline
    policies = [train.run(tiny_train(annotation, method), store).artifact for method in ("compiler", "gail", "bc")]
    tiers = Demonstrators.of(trained).tiers()
    table = demo.outcome_table(0.5, 0.42, policies, tiers)
    assert table.columns == ["true α", "α̂", "compiler", "gail", "bc", "expert (mean / sampled)",
                             "non-expert-2 (mean / sampled)", "non-expert-1 (mean / sampled)"]
    row = table.rows[0]
    assert row[:2] == ["0.50", "0.420"]
    assert row[2].startswith(f"{policies[0].metrics.final_return_mean:.1f}")
    # the tiers in the learners' action mode (the mean action), not the sampled mode the pool was collected in
    expert = next(t for t in tiers if t["tier"] == "expert")
    assert row[5] == f"{expert['deterministic_return_mean']:.1f} / {expert['stochastic_return_mean']:.1f}"


def test_demo_verdict_compares_each_learner_with_the_expert_tier_in_the_same_mode(pipeline, annotation):
    from dataclasses import replace

    from vpil_data import demo

    store, trained, _ = pipeline
    policies = [train.run(tiny_train(annotation, method), store).artifact for method in ("gail", "bc")]
    tiers = Demonstrators.of(trained).tiers()
    expert = next(t for t in tiers if t["tier"] == "expert")["deterministic_return_mean"]

    def learner(method: str, final: float):  # a policy artifact whose final return is set
        return replace(policies[0], manifest={**policies[0].manifest,
                                              "metrics": {**policies[0].manifest["metrics"], "method": method,
                                                          "final_return_mean": final}})

    near, far = expert - 1.0, expert - 10.0
    assert demo.nearest_is_compiler_e([learner("compiler-e", near), learner("gail", far), learner("bc", far)], tiers)
    assert not demo.nearest_is_compiler_e([learner("compiler-e", far), learner("gail", near), learner("bc", far)], tiers)
    # above the expert counts as far as below it: nearness, not size
    assert not demo.nearest_is_compiler_e([learner("compiler-e", expert + 20), learner("gail", far), learner("bc", far)],
                                          tiers)


@pytest.mark.parametrize("penalty", [0.0, 10.0])
def test_discriminator_learns_to_reward_demonstration_like_samples(penalty):
    from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer

    rng = np.random.default_rng(0)
    demonstrations = rng.normal(1.0, 0.5, (2000, 3))
    policy_samples = rng.normal(-1.0, 0.5, (2000, 3))
    trainer = DiscriminatorTrainer({objectives.GAMMA_PLUS: demonstrations},
                                   {objectives.GAMMA_PLUS: np.arange(len(demonstrations)) // 100}, objectives.gail(),
                                   DiscriminatorConfig(hidden=(32,), updates=300, learning_rate=1e-3,
                                                       gradient_penalty=penalty), seeds=0)
    stats, = trainer.update(policy_samples[None])
    expert_like = trainer.reward(demonstrations[None, :100], "neg-log-d")
    policy_like = trainer.reward(policy_samples[None, :100], "neg-log-d")
    assert expert_like.mean() > policy_like.mean() + (1.0 if not penalty else 0.2)
    if not penalty:
        assert stats["discriminator_accuracy"] > 0.95
    if penalty:  # the penalised critic stays near 1-Lipschitz between the two samples
        points = torch.as_tensor(np.linspace(-1, 1, 50)[None, :, None].repeat(3, 2), dtype=torch.float32).requires_grad_(True)
        gradient, = torch.autograd.grad(trainer.network(points).sum(), points)
        assert gradient.norm(dim=-1).max() < 3.0


def test_discriminator_state_round_trip():
    from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer

    rng = np.random.default_rng(1)
    data = {objectives.GAMMA_PLUS: rng.normal(size=(100, 2)), objectives.GAMMA_MINUS: rng.normal(size=(100, 2))}
    trajectories = {k: np.arange(100) // 10 for k in data}
    make = lambda: DiscriminatorTrainer(data, trajectories, objectives.compiler(0.3), DiscriminatorConfig(hidden=(8,)),  # noqa: E731
                                        seeds=0)
    a, policy = make(), rng.normal(size=(1, 64, 2))
    a.update(policy)
    buffer = io.BytesIO()
    torch.save(a.state(), buffer)  # as a checkpoint travels: through a file
    buffer.seek(0)
    b = make()
    b.load_state(torch.load(buffer, weights_only=False))
    assert a.update(policy) == b.update(policy)


def test_rollout_weights_count_every_policy_episode_once():
    from vpil_data.imitation.sampling import rollout_weights

    dones = np.zeros((6, 2))
    dones[1, 0] = dones[4, 1] = 1
    # env 0: an episode begun 3 steps before the rollout ends after step 1 (T = 5), then one runs on
    # (4 steps so far, typical length 10: T = 10); env 1: T = 5, then a new one 1 step old (T = 10).
    weights = rollout_weights(dones, np.array([3, 0]), 10.0, "episode").reshape(6, 2)
    np.testing.assert_allclose(weights[:, 0], [1 / 5] * 2 + [1 / 10] * 4)
    np.testing.assert_allclose(weights[:, 1], [1 / 5] * 5 + [1 / 10])
    # a running episode already longer than the typical one counts its length so far
    assert rollout_weights(np.zeros((4, 1)), np.array([20]), 10.0, "episode")[0] == pytest.approx(1 / 24)
    assert rollout_weights(dones, np.array([3, 0]), 10.0, "transition") is None


def test_d_sampling_overrides_the_methods_own(pipeline, annotation):
    from vpil_data.imitation.discriminator import DiscriminatorConfig

    store, _, _ = pipeline
    balanced = train.run(tiny_train(annotation, "compiler"), store).artifact
    assert balanced.metrics.discriminator_sampling == "episode"
    uniform = train.run(tiny_train(annotation, "compiler", name="uniform", adversarial=AdversarialConfig(
        ppo=TINY.ppo, discriminator=DiscriminatorConfig(sampling="transition"))), store).artifact
    assert uniform.metrics.discriminator_sampling == "transition"
    assert uniform.manifest["files"]["policy.pt"]["sha256"] != balanced.manifest["files"]["policy.pt"]["sha256"]
    result = in_process(store.root, "train", "--annotation", annotation.ref, "--method", "gail", "--d-sampling", "nope")
    assert result.returncode == 2 and "nope" in result.stderr


def test_policy_weights_decide_which_policy_rows_the_discriminator_sees():
    from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer

    rng = np.random.default_rng(2)
    demonstrations = rng.normal(-1.0, 0.3, (1000, 2))
    # the policy's second half looks exactly like the demonstrations but weighs nothing
    policy = np.concatenate([rng.normal(1.0, 0.3, (500, 2)), demonstrations[:500]])
    weights = np.r_[np.ones(500), np.zeros(500)]
    trainer = DiscriminatorTrainer({objectives.GAMMA_PLUS: demonstrations},
                                   {objectives.GAMMA_PLUS: np.arange(1000) // 50}, objectives.gail(),
                                   DiscriminatorConfig(hidden=(16,), updates=200, learning_rate=3e-3), seeds=0)
    stats, = trainer.update(policy[None], [weights])
    assert stats["discriminator_accuracy"] > 0.95  # with the zero-weight rows drawn it could not pass 0.75


def test_an_adversarial_round_weights_the_policys_episodes(pipeline, annotation, monkeypatch):
    """In a real round, the discriminator gets the rollout's rows weighted 1/T per episode."""
    from vpil_data.imitation import adversarial, sampling
    from vpil_data.rl.vec_env import VecEnv

    store, _, pool = pipeline
    spec = Pool.of(pool).env
    gamma = Annotation.of(annotation).gamma()
    pairs = {objectives.GAMMA_PLUS: gamma.plus.features(), objectives.GAMMA_MINUS: gamma.minus.features()}
    trajectories = {objectives.GAMMA_PLUS: gamma.plus.trajectories, objectives.GAMMA_MINUS: gamma.minus.trajectories}
    trainer = discriminator_trainer(spec.describe(), pairs, trajectories, objectives.compiler(0.5), TINY, 2048, 0)
    seen = {}
    update = trainer.source.update
    monkeypatch.setattr(trainer.source, "update",
                        lambda samples, weights=None: seen.setdefault("weights", weights) is None or update(samples, weights))
    collect_rollout = trainer.learner.collect
    monkeypatch.setattr(trainer.learner, "collect", lambda envs: seen.setdefault("rollout", collect_rollout(envs)))
    with VecEnv(spec, TINY.ppo.n_envs, 1) as envs:
        trainer.learner.start(envs)
        trainer.round(envs)
    dones = seen["rollout"].dones[:, 0]  # the one seed's
    assert dones.any()  # InvertedPendulum's random start policy falls within the rollout
    typical = np.mean([length for _, _, length in trainer.learner.episodes[0]])  # the episodes it finished
    expected = sampling.rollout_weights(dones, np.zeros(TINY.ppo.n_envs), typical, "episode")
    weights, = seen["weights"]
    np.testing.assert_allclose(weights, expected)
    # a finished episode of T steps: its rows weigh 1/T each, one episode's worth in all
    column = dones[:, 0]
    end = int(np.flatnonzero(column)[0])
    np.testing.assert_allclose(weights.reshape(dones.shape)[: end + 1, 0], 1 / (end + 1))


def test_a_reference_stored_before_the_per_mode_one_still_reads():
    old = Reference.from_record({"random_return": 10.0, "expert_return": 110.0})
    assert old.normalise(60.0, True) == old.normalise(60.0, False) == pytest.approx(0.5)
    new = Reference.from_record({"random_return": 10.0, "expert_deterministic": 210.0, "expert_stochastic": 110.0})
    assert (new.normalise(110.0, True), new.normalise(110.0, False)) == (pytest.approx(0.5), pytest.approx(1.0))


def test_the_policys_samples_carry_the_actions_the_env_executed(pipeline, annotation, monkeypatch):
    """The pools hold clipped actions; so must the policy's rows the discriminator sees, or it
    could tell the sides apart by actions outside the bounds alone."""
    from vpil_data.imitation import adversarial
    from vpil_data.rl.vec_env import VecEnv

    store, _, pool = pipeline
    spec = Pool.of(pool).env
    info = spec.describe()
    gamma = Annotation.of(annotation).gamma()
    pairs = {objectives.GAMMA_PLUS: gamma.plus.features(), objectives.GAMMA_MINUS: gamma.minus.features()}
    trajectories = {objectives.GAMMA_PLUS: gamma.plus.trajectories, objectives.GAMMA_MINUS: gamma.minus.trajectories}
    trainer = discriminator_trainer(info, pairs, trajectories, objectives.compiler(0.5), TINY, 2048, 0)
    seen = {}
    monkeypatch.setattr(trainer.source, "update",
                        lambda samples, weights=None: seen.setdefault("samples", samples) is None or [{}])
    collect_rollout = trainer.learner.collect
    monkeypatch.setattr(trainer.learner, "collect", lambda envs: seen.setdefault("rollout", collect_rollout(envs)))
    with VecEnv(spec, TINY.ppo.n_envs, 1) as envs:
        trainer.learner.start(envs)
        trainer.round(envs)
    _, raw = seen["rollout"].transitions()
    assert (np.abs(raw) > info.action_high).any()  # the Gaussian policy samples past the bounds
    actions = seen["samples"][..., info.obs_dim:]
    assert (actions <= info.action_high).all() and (actions >= info.action_low).all()
    np.testing.assert_array_equal(actions, np.clip(raw, info.action_low, info.action_high))
