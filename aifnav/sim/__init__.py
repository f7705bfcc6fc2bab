"""MuJoCo digital twin of the paper's room (DESIGN §5, paper Section IV-B).

MuJoCo picks its OpenGL backend when it is first imported; offscreen rendering on a headless
machine needs EGL, so it is the default here (set ``MUJOCO_GL`` yourself to override).
"""

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")
# PyOpenGL announces at INFO that its optional C accelerator is missing; that is not news.
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)
