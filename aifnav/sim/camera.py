"""Offscreen rendering of the robot's wide-angle camera (and an overhead view for maps).

``mujoco.Renderer`` on EGL; the model already has shadows and multisampling off
(:mod:`aifnav.sim.scene`). The robot's own geoms (group 3) are hidden from its camera.
"""

from __future__ import annotations

import numpy as np


class Camera:
    """Renders one named camera of ``model`` at ``hw`` = (H, W)."""

    def __init__(self, model, hw: tuple[int, int], camera: str = "front",
                 hidden_groups: tuple[int, ...] = (3,)) -> None:
        import mujoco

        h, w = (int(v) for v in hw)
        if h <= 0 or w <= 0:
            raise ValueError(f"camera_hw must be positive (H, W), got {hw}")
        self._mj = mujoco
        self.model, self.camera, self.hw = model, camera, (h, w)
        self.renderer = mujoco.Renderer(model, h, w)
        self.option = mujoco.MjvOption()
        for g in hidden_groups:
            self.option.geomgroup[g] = 0

    def render(self, data) -> np.ndarray:
        """(H, W, 3) uint8 RGB of ``data``'s current kinematics (call ``mj_kinematics`` and
        ``mj_camlight`` first)."""
        self.renderer.update_scene(data, camera=self.camera, scene_option=self.option)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()
