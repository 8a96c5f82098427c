"""What the in-context families' ManiSkill3 scenes share: a table, coloured 4 cm cubes, the cameras, and a
layout drawn from the episode seed alone.

Six cells of a jittered 2 x 3 grid are shuffled per episode; the cubes take the first cells (colour order)
and a family's other objects (CubeToZone's zones) the next ones, so no two objects start touching. A
family's ``__init__`` arguments change only its success test, so two variants reset with one seed give
identical observations. Imported only by the family scene modules (it imports the simulator).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.envs.utils import randomization
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

CUBE_HALF_SIZE = 0.02
COLORS = {
    "red": [0.9, 0.1, 0.1, 1], "green": [0.1, 0.75, 0.1, 1], "blue": [0.1, 0.2, 0.9, 1],
    "yellow": [1.0, 0.85, 0.0, 1], "purple": [0.55, 0.2, 0.8, 1], "white": [1.0, 1.0, 1.0, 1],
}
#: grid cell centres (x, y) in metres, table frame (the robot base stands at x = -0.615)
CELLS = torch.tensor([[x, y] for x in (-0.07, 0.07) for y in (-0.15, 0.0, 0.15)])
CELL_JITTER = 0.02


class TabletopCubesEnv(BaseEnv):
    """Table, robot, cameras and the family's cubes (``CUBES``, colour names); subclasses add their objects
    in ``_load_scene`` and place them on the cells :meth:`_place_cubes` returns."""

    SUPPORTED_ROBOTS = ["panda", "panda_wristcam"]
    CUBES: tuple[str, ...] = ()

    def __init__(self, *args, robot_uids="panda", robot_init_qpos_noise=0.02, **kwargs):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=[-0.1, 0, 0.1])
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.6, 0.7, 0.6], [0.0, 0.0, 0.35])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.cubes = [
            actors.build_cube(self.scene, half_size=CUBE_HALF_SIZE, color=COLORS[c], name=f"{c}_cube",
                              initial_pose=sapien.Pose(p=[0.5 + 0.1 * i, 0, 0.1]))
            for i, c in enumerate(self.CUBES)
        ]

    def _place_cubes(self, env_idx: torch.Tensor) -> torch.Tensor:
        """Reset the table and put each cube on its cell with a random yaw; returns every cell's jittered
        centre ``(b, 6, 2)``, the cubes' first, for the subclass's other objects. Call inside
        ``torch.device(self.device)``; the random draws' order fixes the layout of a seed."""
        b = len(env_idx)
        self.table_scene.initialize(env_idx)
        cells = CELLS.to(self.device)[torch.argsort(torch.rand(b, len(CELLS)), dim=1)]  # (b, 6, 2)
        xy = cells + (torch.rand(b, len(CELLS), 2) * 2 - 1) * CELL_JITTER
        for i, cube in enumerate(self.cubes):
            p = torch.zeros(b, 3)
            p[:, :2], p[:, 2] = xy[:, i], CUBE_HALF_SIZE
            q = randomization.random_quaternions(b, lock_x=True, lock_y=True, lock_z=False)
            cube.set_pose(Pose.create_from_pq(p=p, q=q))
        return xy
