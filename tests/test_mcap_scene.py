"""The robot in an MCAP log: body poses and frames, read back with the mcap package's own reader
and checked against MuJoCo's poses of the live run at the same step."""

import base64
import hashlib
import io
import json
from collections import defaultdict
from importlib.resources import files
from types import SimpleNamespace

import jsonschema
import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

import vpil_schemas
from test_cli import assert_bad_input, in_process
from test_replay import live_episode
from vpil_data.envs import replay as replay_module
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats.mcap_log import write_episodes
from vpil_data.formats.mcap_scene import McapScene
from vpil_data.kinds import Pool
from vpil_data.stages import collect
from vpil_data.stages.base import config_dict

FOXGLOVE_BLOBS = {"foxglove.FrameTransform": "2d9930a9406392c76d162bffa41a243f2b8c38d4",
                  "foxglove.CompressedImage": "9a2f620632fe781420f735cb6755ab60d024d7c3"}
"""git blob ids of schemas/jsonschema/{FrameTransform,CompressedImage}.json in foxglove/foxglove-sdk at sdk/v0.26.0."""
SIZE = (64, 48)


def read_log(path):
    """Every message of an MCAP file by topic, as (schema, channel, log time, decoded JSON)."""
    topics = defaultdict(list)
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            topics[channel.topic].append((schema, channel, message.log_time, json.loads(message.data)))
    return topics


def stamp(message) -> int:
    return message["timestamp"]["sec"] * 1_000_000_000 + message["timestamp"]["nsec"]


def body_names(env_id):
    model = EnvSpec(env_id).make().unwrapped.model
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(model.nbody)]


@pytest.fixture(scope="module", params=["Hopper-v5", "HalfCheetah-v5"])
def logged(request, tmp_path_factory):
    """A live episode (with MuJoCo's poses at every step) written with poses and frames, read back."""
    env_id = request.param
    episode, xpos, xquat, root = live_episode(env_id, seed=3, steps=60)
    path = tmp_path_factory.mktemp("scene") / "scene.mcap"
    spec = EnvSpec(env_id)
    write_episodes(path, [episode], env_id=env_id, dt=spec.describe().dt, env=spec,
                   scene=McapScene(poses=True, frames=True, frame_width=SIZE[0], frame_height=SIZE[1]))
    return env_id, episode, xpos, xquat, read_log(path)


def test_poses_are_mujocos_xpos_and_xquat_at_the_same_step(logged):
    env_id, episode, xpos, xquat, topics = logged
    observed_at = {doc["t"]: log_time for _, _, log_time, doc in topics["/observation"]}
    names = body_names(env_id)
    by_time = defaultdict(dict)
    for _, _, log_time, message in topics["/tf"]:
        assert message["parent_frame_id"] == "world"
        assert stamp(message) == log_time
        by_time[log_time][message["child_frame_id"]] = message
    assert sorted(by_time) == [observed_at[t] for t in range(episode.length + 1)]
    for t in range(episode.length + 1):
        poses = by_time[observed_at[t]]
        assert list(poses) == names[1:]  # every body but the world, in MuJoCo's order
        for body, name in enumerate(names[1:], start=1):
            translation, rotation = poses[name]["translation"], poses[name]["rotation"]
            # the root's x is not in the observation: the replay steps it, one float32 rounding per step
            np.testing.assert_allclose([translation[k] for k in "xyz"], xpos[t, body], atol=1e-6)
            # MuJoCo's (w, x, y, z) is Foxglove's {x, y, z, w}
            np.testing.assert_allclose([rotation[k] for k in "wxyz"], xquat[t, body], atol=1e-6)
    torso = [by_time[observed_at[t]]["torso"]["translation"]["x"] for t in (0, episode.length)]
    assert abs(torso[1] - torso[0]) > 1e-3, "the test episode should move the root"


def test_frames_are_jpegs_of_the_size_asked_at_their_steps_time(logged):
    env_id, episode, _, _, topics = logged
    stride = McapScene().stride(EnvSpec(env_id).describe().dt)
    assert stride == {"Hopper-v5": 4, "HalfCheetah-v5": 1}[env_id]  # about 30 frames per second
    observed_at = {doc["t"]: log_time for _, _, log_time, doc in topics["/observation"]}
    frames = topics["/camera"]
    assert [log_time for _, _, log_time, _ in frames] == [observed_at[t] for t in range(0, episode.length + 1, stride)]
    pictures = []
    for _, _, log_time, message in frames:
        assert stamp(message) == log_time and (message["format"], message["frame_id"]) == ("jpeg", "camera")
        image = Image.open(io.BytesIO(base64.b64decode(message["data"], validate=True)))
        assert (image.format, image.size, image.mode) == ("JPEG", SIZE, "RGB")
        pictures.append(np.asarray(image))
    assert pictures[0].std() > 5 and not np.array_equal(pictures[0], pictures[-1])  # a scene, and it moves


def test_messages_match_the_stored_foxglove_schemas(logged):
    *_, topics = logged
    for topic, name in (("/tf", "foxglove.FrameTransform"), ("/camera", "foxglove.CompressedImage")):
        stored = files(vpil_schemas).joinpath(f"{name}.schema.json").read_bytes()
        # the stored file is the published schema, unedited: its git blob id is the one upstream
        assert hashlib.sha1(b"blob %d\0" % len(stored) + stored).hexdigest() == FOXGLOVE_BLOBS[name]
        validator = jsonschema.Draft202012Validator(vpil_schemas.load(name))
        for schema, channel, _, message in topics[topic]:
            assert (schema.name, schema.encoding, channel.message_encoding) == (name, "jsonschema", "json")
            assert schema.data == stored
            validator.validate(message)
            assert set(message) == set(vpil_schemas.load(name)["properties"])  # nothing of vpil's added


def test_an_env_that_cannot_be_replayed_is_refused_before_anything_is_read_or_written(tmp_path):
    def episodes():
        raise AssertionError("the episodes were read")
        yield

    spec = EnvSpec("InvertedDoublePendulum-v5")
    with pytest.raises(InputError, match="cannot replay InvertedDoublePendulum-v5 episodes"):
        write_episodes(tmp_path / "x.mcap", episodes(), env_id=spec.env_id, dt=0.05, env=spec,
                       scene=McapScene(poses=True))
    assert list(tmp_path.iterdir()) == []


def test_scene_settings_stay_out_of_the_fingerprint_at_their_defaults(pipeline):
    _, trained, pool = pipeline
    # the pool of the fixture (--mcap, no poses or frames) has the config pools had before these settings
    assert set(pool.manifest["config"]) == {"demonstrators", "episodes", "seed", "deterministic", "mcap", "n_envs",
                                            "name", "env_id", "env_kwargs"}
    config = collect.CollectConfig(trained.ref, mcap=True, mcap_scene=McapScene(poses=True, frame_stride=None))
    assert config_dict(config, ("mcap_scene",))["mcap_scene"] == {"poses": True}


def test_collect_with_poses_and_frames_end_to_end(pipeline):
    store, trained, _ = pipeline
    result = in_process(store.root, "collect", "--demonstrators", f"demonstrators/{trained.ref}", "--episodes", "1",
                  "--mcap", "--mcap-poses", "--mcap-frames", "--mcap-frame-width", "64", "--mcap-frame-height", "48",
                  "--mcap-frame-stride", "5", "--name", "scene-pool")
    assert result.returncode == 0, result.stderr
    pool = store.resolve("pool/scene-pool@1")
    assert pool.manifest["config"]["mcap_scene"] == {"poses": True, "frames": True, "frame_width": 64,
                                                     "frame_height": 48, "frame_stride": 5}
    lengths = [row["length"] for row in Pool.of(pool).episodes()]
    shown = in_process(store.root, "inspect", str(pool.path / "trajectories.mcap"))
    assert shown.returncode == 0, shown.stderr
    lines = shown.stdout.splitlines()
    tf = next(line for line in lines if "/tf" in line and "msgs" in line)
    camera = next(line for line in lines if "/camera" in line and "msgs" in line)
    # InvertedPendulum: bodies cart and pole; a frame every 5th step of each episode
    assert f"{2 * sum(n + 1 for n in lengths)} msgs" in tf and "foxglove.FrameTransform" in tf
    assert f"{sum(n // 5 + 1 for n in lengths)} msgs" in camera and "foxglove.CompressedImage" in camera
    assert "robot for Foxglove" in shown.stdout and "3D panel" in shown.stdout and "Image panel" in shown.stdout


def test_export_puts_the_scene_in_its_mcap_log_and_refuses_it_for_minari(pipeline, tmp_path):
    store, _, pool = pipeline
    result = in_process(store.root, "export", "mcap", f"pool/{pool.ref}", str(tmp_path / "logs"), "--mcap-poses")
    assert result.returncode == 0, result.stderr
    lengths = [row["length"] for row in Pool.of(pool).episodes()]
    shown = in_process(store.root, "inspect", result.stdout.strip())
    assert shown.returncode == 0, shown.stderr
    tf = next(line for line in shown.stdout.splitlines() if "/tf" in line and "msgs" in line)
    assert f"{2 * sum(n + 1 for n in lengths)} msgs" in tf  # InvertedPendulum: cart and pole, every state
    refused = in_process(store.root, "export", "minari", f"pool/{pool.ref}", str(tmp_path / "dataset"), "--mcap-frames")
    assert_bad_input(refused, "--mcap-frames needs the mcap format")
    assert not (tmp_path / "dataset").exists()


@pytest.mark.parametrize("args, words", [
    (["--mcap-poses"], ["--mcap-poses needs --mcap"]),
    (["--mcap-frames"], ["--mcap-frames needs --mcap"]),
    (["--mcap", "--mcap-poses", "--mcap-frame-width", "64"], ["--mcap-frame-width needs --mcap-frames"]),
    (["--mcap", "--mcap-frame-stride", "2"], ["--mcap-frame-stride needs --mcap-frames"]),
    (["--mcap", "--mcap-frames", "--mcap-frame-height", "0"], ["--mcap-frame-height must be 1 to 4096"]),
    (["--mcap", "--mcap-frames", "--mcap-frame-stride", "0"], ["--mcap-frame-stride must be positive"]),
])
def test_contradicting_scene_options_are_refused(pipeline, args, words):
    from click.testing import CliRunner

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli

    store, trained, _ = pipeline

    def run(*command):  # in process: twelve interpreter starts would cost a minute of the suite
        result = CliRunner().invoke(cli, ["--store", str(store.root), *command])
        return SimpleNamespace(returncode=result.exit_code, stderr=result.stderr)

    assert_bad_input(run("collect", "--demonstrators", f"demonstrators/{trained.ref}", *args), *words)
    # evaluate's --mcap names the file; its checks come before the policy is looked up
    evaluate_args = [part for arg in args for part in (["--mcap", "x.mcap"] if arg == "--mcap" else [arg])]
    assert_bad_input(run("evaluate", "no-such-policy", *evaluate_args), *words)


def test_collect_refuses_an_env_it_cannot_replay_before_the_rollouts(pipeline, monkeypatch):
    store, trained, _ = pipeline
    monkeypatch.delitem(replay_module._EXCLUDED_POSITIONS, "InvertedPendulumEnv")  # as if it were not replayable

    def no_rollouts(*args, **kwargs):
        raise AssertionError("rolled out before refusing")

    monkeypatch.setattr(collect, "run_episodes", no_rollouts)
    before = [p.ref for p in store.list("pool")]
    with pytest.raises(InputError, match="cannot replay InvertedPendulum-v5 episodes"):
        collect.run(collect.CollectConfig(trained.ref, episodes=1, mcap=True, mcap_scene=McapScene(frames=True),
                                          name="refused"), store)
    assert [p.ref for p in store.list("pool")] == before
