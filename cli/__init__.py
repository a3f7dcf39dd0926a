"""The ``vpil`` command line (installed as the package ``vpil_cli``)."""

import os

# Drawing episodes (vpil label serve, --mcap-frames) needs an OpenGL; on a machine without a
# display MuJoCo's default (GLFW) cannot open one, and MuJoCo reads the choice when first
# imported, so it is made here, before anything imports it. A user's own MUJOCO_GL wins.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
