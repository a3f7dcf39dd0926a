"""The public Python API: the guide's worked example runs as printed, and the API's choices are the CLI's."""

import re
from pathlib import Path

import pytest

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guide.md"


def guide_example() -> str:
    section = GUIDE.read_text().split("## From Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S)[1]


@pytest.mark.slow
def test_the_guides_python_example_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(guide_example(), str(GUIDE), "exec"), namespace)
    printed = capsys.readouterr().out
    assert "α̂ = " in printed and "normalised return" in printed
    from vpil_data.kinds import AlphaEstimate, Policy

    assert isinstance(namespace["policy"], Policy) and isinstance(namespace["estimate"], AlphaEstimate)
    # a second run of the same settings reuses every artifact
    again = namespace["vpil"].train(namespace["store"], annotation=namespace["annotation"], method="compiler-e",
                                    alpha_estimate=namespace["estimate"], accept_flagged_alpha=True, steps=10_000,
                                    eval_every=5_000, eval_episodes=3)
    assert again == namespace["policy"]


def test_compiler_e_without_an_estimate_is_composed_above_the_stage(pipeline):
    """The train stage needs an alpha-estimate; the API (what `vpil train` calls) makes one first,
    with the protocol asked for, and the policy records it as its input."""
    from test_train import TINY

    from vpil_data import api
    from vpil_data.errors import InputError
    from vpil_data.stages import train

    store, _, pool = pipeline
    annotation = api.annotate(store, pool=pool, alpha=0.3333, n_trajectories=6, name="api-composed")
    # six trajectories: the α̂ is a guess, trained on because told to (what is tested is the composition)
    settings = dict(method="compiler-e", steps=512, eval_every=512, eval_episodes=2, adversarial=TINY,
                    accept_flagged_alpha=True)
    with pytest.raises(InputError, match="alpha-estimate"):
        train.run(api.TrainConfig(annotation.ref, **settings), store)
    policy = api.train(store, annotation=annotation, **settings)
    estimate = policy.input(api.AlphaEstimate)
    assert estimate.annotation() == annotation and estimate.protocol == "measured"
    assert policy.metrics.alpha == estimate.alpha and policy.metrics.alpha_protocol == "measured"
    assert api.train(store, annotation=annotation, **settings) == policy  # reused, estimate included


def test_the_api_and_the_cli_offer_the_same_settings():
    """Every CLI option that sets a config field has that field's default and help."""
    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli
    from vpil_data import api
    from vpil_data.configs import describe

    for name, config_class in (("collect", api.CollectConfig), ("occupancy", api.OccupancyConfig),
                               ("train", api.TrainConfig)):
        command = cli.commands[name]
        for param in command.params:
            path = param.name.replace("__", ".")
            try:
                info = describe(config_class, path)
            except KeyError:
                continue  # --force, --resume: not settings of the artifact
            assert param.help, (name, param.name)
            if param.required:  # no default to show, and click refuses a command without it
                assert info.default is None, (name, param.name)
            elif param.multiple:  # several values train together (vpil train --method): the default is one
                assert param.default == (info.default,), (name, param.name)
            elif param.name not in ("adversarial__ppo",):  # a preset name stands for its PPOConfig
                assert param.default == info.default, (name, param.name)
