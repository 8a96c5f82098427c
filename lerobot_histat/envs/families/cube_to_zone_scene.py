"""The CubeToZone scene as a ManiSkill3 env, ``gym.make("CubeToZone-v1", cube="red", zone="yellow")``.

Importing this module registers ``CubeToZone-v1`` with ManiSkill (it imports the simulator, so only
``envs/maniskill.py`` imports it, when an env is built). The layout is drawn from the episode seed alone:
six cells of a jittered 2 x 3 grid on the table, shuffled, give three cubes and three zones their places, so
cubes never start in a zone or touching each other, and the ``cube``/``zone`` arguments change nothing but
the success test.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from transforms3d.euler import euler2quat

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.envs.families.tabletop_cubes_scene import COLORS, CUBE_HALF_SIZE, TabletopCubesEnv

ZONE_RADIUS = 0.045
#: a cube counts as in a zone when its centre is this close to the zone's centre (in the plane)
IN_ZONE_RADIUS = 0.035


@register_env("CubeToZone-v1", max_episode_steps=200)
class CubeToZoneEnv(TabletopCubesEnv):
    """Three cubes, three flat zones; success: cube ``cube`` resting in zone ``zone``, released, still."""

    CUBES = CUBE_TO_ZONE.cubes

    def __init__(self, *args, cube: str = "red", zone: str = "yellow", **kwargs):
        if cube not in CUBE_TO_ZONE.cubes or zone not in CUBE_TO_ZONE.zones:
            raise ValueError(f"CubeToZone-v1: cube must be one of {CUBE_TO_ZONE.cubes} and zone one of "
                             f"{CUBE_TO_ZONE.zones}, got cube={cube!r} zone={zone!r}")
        self.target_cube, self.target_zone = CUBE_TO_ZONE.cubes.index(cube), CUBE_TO_ZONE.zones.index(zone)
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        # Visual only (no collision, kinematic): a zone is a mark on the table, as PushCube's target.
        self.zones = [
            actors.build_cylinder(self.scene, radius=ZONE_RADIUS, half_length=1e-4, color=COLORS[z],
                                  name=f"{z}_zone", body_type="kinematic", add_collision=False,
                                  initial_pose=sapien.Pose(p=[0.5 + 0.1 * i, 0.3, 1e-3]))
            for i, z in enumerate(CUBE_TO_ZONE.zones)
        ]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            xy = self._place_cubes(env_idx)
            for j, zone in enumerate(self.zones):
                p = torch.zeros(b, 3)
                p[:, :2], p[:, 2] = xy[:, len(self.cubes) + j], 1e-3
                zone.set_pose(Pose.create_from_pq(p=p, q=euler2quat(0, np.pi / 2, 0)))

    def placed(self) -> torch.Tensor:
        """``(b, cubes, zones)``: cube i rests in zone j, released and still (every pair's success test)."""
        rows = []
        for cube in self.cubes:
            p = cube.pose.p
            resting = (p[:, 2] < CUBE_HALF_SIZE + 0.005) & cube.is_static(lin_thresh=1e-2, ang_thresh=0.5)
            resting &= ~self.agent.is_grasping(cube)
            near = torch.stack([torch.linalg.norm(p[:, :2] - z.pose.p[:, :2], dim=1) < IN_ZONE_RADIUS
                                for z in self.zones], dim=1)
            rows.append(near & resting[:, None])
        return torch.stack(rows, dim=1)

    def evaluate(self):
        placed = self.placed()
        return {"success": placed[:, self.target_cube, self.target_zone], "placed": placed}

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose)
        if "state" in self.obs_mode:
            for c, cube in zip(CUBE_TO_ZONE.cubes, self.cubes):
                obs[f"{c}_cube_pose"] = cube.pose.raw_pose
            for z, zone in zip(CUBE_TO_ZONE.zones, self.zones):
                obs[f"{z}_zone_pos"] = zone.pose.p
        return obs

    def compute_dense_reward(self, obs, action: torch.Tensor, info: dict):
        # A shaped reward for RL users: reach the cube, then bring it to the zone.
        cube, zone = self.cubes[self.target_cube], self.zones[self.target_zone]
        reach = torch.linalg.norm(self.agent.tcp.pose.p - cube.pose.p, dim=1)
        place = torch.linalg.norm(cube.pose.p[:, :2] - zone.pose.p[:, :2], dim=1)
        return (1 - torch.tanh(5 * reach)) + 2 * (1 - torch.tanh(5 * place)) + 3 * info["success"].float()

    def compute_normalized_dense_reward(self, obs, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / 6
