"""EnvSpec.make: what making an env leaves behind besides the env."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

MAKE_HALF_CHEETAH_THREE_TIMES = textwrap.dedent("""
    from vpil_data.envs.spec import EnvSpec
    from vpil_data.rl.vec_env import VecEnv
    for _ in range(3):
        EnvSpec("HalfCheetah-v5").make().close()
    with VecEnv(EnvSpec("HalfCheetah-v5"), 2, n_workers=2) as envs:  # a forked worker makes one too
        envs.reset([0, 1])
""")


def test_mujoco_model_warnings_are_logged_once_and_leave_no_file(tmp_path):
    # HalfCheetah-v5's model warns at every load (its deprecated settotalmass)
    done = subprocess.run([sys.executable, "-c", MAKE_HALF_CHEETAH_THREE_TIMES], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert done.returncode == 0, done.stderr
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT in the user's working directory
    assert "settotalmass" not in done.stdout
    assert done.stderr.count("settotalmass") == 1 and "MuJoCo:" in done.stderr, done.stderr
