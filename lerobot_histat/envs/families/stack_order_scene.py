"""The StackOrder scene as a ManiSkill3 env: ``gym.make("StackOrder-v1", bottom=, middle=, top=)``.

Importing this module registers ``StackOrder-v1`` with ManiSkill (it imports the simulator, so only
``envs/maniskill.py`` imports it, when an env is built). The layout is drawn from the episode seed alone, as
CubeToZone's: three of the six cells of the same jittered 2 x 3 grid, shuffled, give the three cubes their
places (centres at least 10 cm apart, so no cube starts touching another), and the
``bottom``/``middle``/``top`` arguments change nothing but the success test.

Success, per stage, as ManiSkill's StackCube judges one cube on another (:meth:`StackOrderEnv.on_matrix`):
stage 1 = middle on bottom, stage 2 = top on middle while stage 1 holds. ``evaluate()`` returns ``success``
(both stages), ``stage`` (stages done, int), ``stage_1``, ``stage_2`` and ``on`` (cube i on cube j, every
pair: what scores a rollout against another order, ``stack_order.stages_completed``).

The LeRobot wrapper (``envs/maniskill.py``) reads the scene's own observation through
:meth:`StackOrderEnv.lerobot_environment_state` and :meth:`StackOrderEnv.lerobot_privileged_state`.
"""

from __future__ import annotations

import numpy as np
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from lerobot_histat.envs.families.stack_order import STACK_ORDER
# the same cubes, cameras and grid as CubeToZone
from lerobot_histat.envs.families.tabletop_cubes_scene import CUBE_HALF_SIZE, TabletopCubesEnv

#: a cube rests on another when their centres are this close in the plane (StackCube's test: the half
#: diagonal of a face plus 5 mm) ...
ON_XY = float(np.linalg.norm([CUBE_HALF_SIZE, CUBE_HALF_SIZE])) + 0.005
#: ... and one cube size apart in height, within this
ON_Z = 0.005
#: PhysX solver position iterations: with ManiSkill's 15 a tower of three cubes on the CPU never comes to
#: rest (the upper two jitter at about 2 cm/s, above StackCube's 1 cm/s "static" threshold, so a standing
#: tower flickers between 0 and 2 stages); with 25 it settles (and sleeps) within a few steps
SOLVER_POSITION_ITERATIONS = 25


@register_env("StackOrder-v1", max_episode_steps=200)
class StackOrderEnv(TabletopCubesEnv):
    """Three cubes; success: ``middle`` resting on ``bottom``, ``top`` resting on ``middle``, released, still."""

    CUBES = STACK_ORDER.cubes

    def __init__(self, *args, bottom: str = "red", middle: str = "green", top: str = "blue", **kwargs):
        order = (bottom, middle, top)
        if sorted(order) != sorted(STACK_ORDER.cubes):
            raise ValueError(f"StackOrder-v1: bottom, middle and top must be the cubes {STACK_ORDER.cubes} "
                             f"in some order, got {order}")
        self.order = tuple(STACK_ORDER.cubes.index(c) for c in order)
        super().__init__(*args, **kwargs)

    @property
    def _default_sim_config(self):
        return SimConfig(scene_config=SceneConfig(solver_position_iterations=SOLVER_POSITION_ITERATIONS))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self._place_cubes(env_idx)

    # -- success -------------------------------------------------------------------------------------
    def grasped(self) -> torch.Tensor:
        """``(b, 3)``: the gripper holds cube i (colour order)."""
        return torch.stack([self.agent.is_grasping(c) for c in self.cubes], dim=1)

    def on_matrix(self, grasped: torch.Tensor | None = None) -> torch.Tensor:
        """``(b, 3, 3)``: cube i rests on cube j (centres within ``ON_XY`` in the plane and one cube size
        apart in height, within ``ON_Z``; cube i still and not grasped), colour order; False on the diagonal."""
        n = len(self.cubes)
        grasped = self.grasped() if grasped is None else grasped
        pos = torch.stack([c.pose.p for c in self.cubes], dim=1)  # (b, n, 3)
        offset = pos[:, :, None] - pos[:, None, :]  # (b, i, j, 3): cube i minus cube j
        xy_ok = torch.linalg.norm(offset[..., :2], dim=-1) <= ON_XY
        z_ok = torch.abs(offset[..., 2] - 2 * CUBE_HALF_SIZE) <= ON_Z
        static = torch.stack([c.is_static(lin_thresh=1e-2, ang_thresh=0.5) for c in self.cubes], dim=1)
        eye = torch.eye(n, dtype=torch.bool, device=pos.device)
        return xy_ok & z_ok & (static & ~grasped)[:, :, None] & ~eye

    def evaluate(self):
        # kept for lerobot_privileged_state: the grasp test is the costliest part of a CPU step, and the
        # simulator state does not change between a step's evaluate() and the next action
        self._last_grasped = self.grasped()
        self._last_on = on = self.on_matrix(self._last_grasped)
        bottom, middle, top = self.order
        stage_1 = on[:, middle, bottom]
        stage_2 = stage_1 & on[:, top, middle]
        return {"success": stage_2, "stage": stage_1.int() + stage_2.int(), "stage_1": stage_1,
                "stage_2": stage_2, "on": on}

    # -- what the LeRobot wrapper reads ----------------------------------------------------------------
    def lerobot_environment_state(self) -> torch.Tensor:
        """``(b, 30)``: the cube poses (7 each), then the TCP-to-cube offsets (3 each), colour order
        (``STACK_ORDER.state_blocks``)."""
        tcp = self.agent.tcp.pose.p
        poses = [c.pose.raw_pose for c in self.cubes]
        offsets = [c.pose.p - tcp for c in self.cubes]
        return torch.cat(poses + offsets, dim=1)

    def lerobot_privileged_state(self) -> dict[str, torch.Tensor]:
        """What the scripted expert reads besides the robot: ``cube_poses (b, 3, 7)``,
        ``cubes_grasped (b, 3)``, ``order (b, 3)`` (bottom, middle, top cube indices) and ``on (b, 3, 3)``; the grasps and ``on`` as the
        last ``evaluate()`` saw them (ManiSkill evaluates at every reset and step)."""
        b = self.num_envs
        return {
            "cube_poses": torch.stack([c.pose.raw_pose for c in self.cubes], dim=1),
            "cubes_grasped": self._last_grasped,
            "order": torch.tensor(self.order, device=self.device).repeat(b, 1),
            "on": self._last_on,
        }

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose)
        if "state" in self.obs_mode:
            for c, cube in zip(STACK_ORDER.cubes, self.cubes):
                obs[f"{c}_cube_pose"] = cube.pose.raw_pose
        return obs

    def compute_dense_reward(self, obs, action: torch.Tensor, info: dict):
        # A shaped reward for RL users: reach the cube to move next, bring it over its support, per stage.
        bottom, middle, top = self.order
        stage = info["stage"]
        mover = torch.where(stage >= 1, torch.full_like(stage, top), torch.full_like(stage, middle))
        support = torch.where(stage >= 1, torch.full_like(stage, middle), torch.full_like(stage, bottom))
        pos = torch.stack([c.pose.p for c in self.cubes], dim=1)
        rows = torch.arange(len(stage), device=pos.device)
        mover_p, support_p = pos[rows, mover], pos[rows, support]
        reach = torch.linalg.norm(self.agent.tcp.pose.p - mover_p, dim=1)
        goal = support_p + torch.tensor([0.0, 0.0, 2 * CUBE_HALF_SIZE], device=pos.device)
        place = torch.linalg.norm(mover_p - goal, dim=1)
        shaped = (1 - torch.tanh(5 * reach)) + (1 - torch.tanh(5 * place))
        return 3 * stage.float() + shaped + 3 * info["success"].float()

    def compute_normalized_dense_reward(self, obs, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / 11
