import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def store(tmp_path):
    from vpil_data.artifacts import Store

    return Store(tmp_path / "store")
