"""Scripted experts for robosuite ``Lift`` and ``Stack`` (Panda and UR5e, ``OSC_POSE`` control).

Both are small phase machines over end-effector targets. They read only
``env.privileged_state()`` (world-frame eef and cube poses, see
``lerobot_histat.envs.robosuite.RobosuiteEnv.privileged_state``) and the action space, and emit
robosuite OSC_POSE deltas: the position target error divided by the controller's 0.05 m per unit
scale, and the orientation error (axis-angle) divided by its 0.5 rad scale, both rotated into the
robot-base frame that OSC_POSE deltas are given in.

Variety between demonstrations comes from the ``rng`` given to ``reset``: the speed limit, gains,
approach height and offsets, grasp depth, gripper closing time, lift / place heights, start delay
and small action noise. A missed grasp is retried (open, rise, approach again), which is what
keeps success high when a cube is knocked.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_histat.experts.base import ScriptedExpert, register_expert

logger = logging.getLogger(__name__)

POS_SCALE = 0.05  # metres per unit of OSC_POSE position action (robosuite's output_max)
ROT_SCALE = 0.5  # radians per unit of OSC_POSE rotation action


def _yaw_of(rot: Rotation) -> float:
    """Heading of the frame's x axis in the world xy plane."""
    x_axis = rot.as_matrix()[:, 0]
    return float(np.arctan2(x_axis[1], x_axis[0]))


def _wrap_quarter(angle: float) -> float:
    """Wrap to [-pi/4, pi/4): a cube (and a parallel gripper on it) is symmetric under 90 deg turns."""
    return float((angle + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def _top_down(yaw: float) -> Rotation:
    """Gripper pointing straight down (site z axis = world -z) with its x axis at ``yaw``."""
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1))


@dataclasses.dataclass
class _Params:
    """Per-episode randomisation of one demonstration."""

    speed: float  # max |action| for translation
    pos_gain: float
    rot_gain: float
    approach_height: float  # above the cube centre before descending
    grasp_offset: np.ndarray  # xy offset of the grasp point from the cube centre
    grasp_depth: float  # eef target z relative to the cube centre
    close_steps: int
    lift_height: float  # above the table
    place_clearance: float  # Stack: gap between cube A and cube B while carrying
    yaw_noise: float
    start_delay: int
    action_noise: float

    @classmethod
    def sample(cls, rng: np.random.Generator, close_steps: tuple[int, int]) -> _Params:
        return cls(
            speed=float(rng.uniform(0.55, 1.0)),
            pos_gain=float(rng.uniform(1.2, 2.0)),
            rot_gain=float(rng.uniform(1.0, 1.6)),
            approach_height=float(rng.uniform(0.06, 0.12)),
            grasp_offset=rng.uniform(-0.004, 0.004, size=2),
            grasp_depth=float(rng.uniform(-0.008, 0.0)),
            close_steps=int(rng.integers(close_steps[0], close_steps[1] + 1)),
            lift_height=float(rng.uniform(0.10, 0.16)),
            place_clearance=float(rng.uniform(0.02, 0.05)),
            yaw_noise=float(rng.uniform(-np.deg2rad(6), np.deg2rad(6))),
            start_delay=int(rng.integers(0, 6)),
            action_noise=float(rng.uniform(0.0, 0.05)),
        )


class _CubeExpert(ScriptedExpert):
    """Shared phase machine: approach above the cube, descend, close, lift (Stack continues)."""

    #: name of the cube to pick in privileged_state (``cube`` for Lift, ``cubeA`` for Stack)
    pick: str = "cube"
    #: (min, max) steps to close the gripper; Robotiq-85 closes slower than Panda's fingers
    close_steps_by_robot = {"Panda": (8, 12), "UR5e": (14, 20)}

    def reset(self, env, rng: np.random.Generator) -> None:
        cfg = getattr(env, "cfg", None)
        if cfg is not None and cfg.control_mode != "OSC_POSE":
            raise ValueError(
                f"the robosuite scripted experts drive OSC_POSE control, got control_mode={cfg.control_mode!r}; "
                "record with --env.control_mode=OSC_POSE"
            )
        robot = getattr(cfg, "robot", "Panda")
        self.rng = rng
        self.p = _Params.sample(rng, self.close_steps_by_robot.get(robot, (10, 16)))
        self.phase = "wait"
        self.phase_steps = 0
        self.retries = 0
        self.grasp_rel: np.ndarray | None = None  # cube centre minus eef at grasp time

    # -- helpers ---------------------------------------------------------------------------
    def _goto(self, s: dict, target_pos: np.ndarray, target_rot: Rotation, gripper: float, env) -> np.ndarray:
        base = Rotation.from_quat(s["base_quat"])
        err_pos = target_pos - s["eef_pos"]
        err_rot = (target_rot * Rotation.from_quat(s["eef_quat"]).inv()).as_rotvec()
        # OSC_POSE deltas are in the base frame; the errors above are in the world frame.
        a_pos = base.inv().apply(err_pos) / POS_SCALE * self.p.pos_gain
        a_rot = base.inv().apply(err_rot) / ROT_SCALE * self.p.rot_gain
        norm = np.linalg.norm(a_pos)
        if norm > self.p.speed:
            a_pos *= self.p.speed / norm
        action = np.zeros(env.action_space.shape, dtype=np.float64)
        action[:3] = a_pos + self.rng.normal(0.0, self.p.action_noise, 3)
        action[3:6] = np.clip(a_rot, -1.0, 1.0)
        action[6] = gripper
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _grasp_rot(self, s: dict) -> Rotation:
        """Top-down orientation whose fingers line up with the cube's faces.

        Of the two such yaws within 90 deg of the start heading, take the smaller turn, unless
        another object is close: then close the fingers at right angles to it so that the outer
        finger does not come down on it.
        """
        cube_yaw = _yaw_of(Rotation.from_quat(s[f"{self.pick}_quat"]))
        yaw = self.ref_yaw + _wrap_quarter(cube_yaw - self.ref_yaw)
        near = self._neighbour(s)
        if near is not None:
            # heading of the closing axis relative to the site's x axis (constant per gripper)
            delta = np.arctan2(s["finger_axis"][1], s["finger_axis"][0]) - _yaw_of(Rotation.from_quat(s["eef_quat"]))
            away = near / np.linalg.norm(near)

            def along(y: float) -> float:
                return abs(np.cos(y + delta) * away[0] + np.sin(y + delta) * away[1])

            alt = yaw + (np.pi / 2 if yaw <= self.ref_yaw else -np.pi / 2)
            if along(alt) < along(yaw):
                yaw = alt
        return _top_down(yaw + self.p.yaw_noise)

    def _neighbour(self, s: dict) -> np.ndarray | None:
        """xy vector from the picked cube to an object close enough to be hit by a finger, if any."""
        return None

    def _set(self, phase: str) -> None:
        logger.debug("phase %s -> %s", self.phase, phase)
        self.phase, self.phase_steps = phase, 0

    # -- phase machine ---------------------------------------------------------------------
    def act(self, env) -> np.ndarray:
        s = env.privileged_state()
        self.phase_steps += 1
        if self.phase == "wait":
            self.hold_rot = Rotation.from_quat(s["eef_quat"])
            self.ref_yaw = _yaw_of(self.hold_rot)
            if self.phase_steps > self.p.start_delay:
                self._set("approach")
            return self._goto(s, s["eef_pos"], self.hold_rot, -1.0, env)
        action = self._pick_phases(s, env)
        if action is None:
            action = self._after_lift(s, env)
        return action

    def _pick_phases(self, s: dict, env) -> np.ndarray | None:
        cube = s[f"{self.pick}_pos"]
        grasp_xy = cube[:2] + self.p.grasp_offset
        if self.phase == "approach":
            self.grasp_rot = self._grasp_rot(s)
            target = np.array([*grasp_xy, cube[2] + self.p.approach_height])
            xy_err = np.linalg.norm(target[:2] - s["eef_pos"][:2])
            rot_err = (self.grasp_rot * Rotation.from_quat(s["eef_quat"]).inv()).magnitude()
            if (xy_err < 0.008 and abs(target[2] - s["eef_pos"][2]) < 0.02 and rot_err < 0.08) or (
                self.phase_steps > 80
            ):
                self._set("descend")
            return self._goto(s, target, self.grasp_rot, -1.0, env)
        if self.phase == "descend":
            target = np.array([*grasp_xy, cube[2] + self.p.grasp_depth])
            if abs(target[2] - s["eef_pos"][2]) < 0.006 or self.phase_steps > 40:
                self._set("close")
            return self._goto(s, target, self.grasp_rot, -1.0, env)
        if self.phase == "close":
            target = np.array([*grasp_xy, cube[2] + self.p.grasp_depth])
            if self.phase_steps >= self.p.close_steps:
                self.grasp_rel = cube - s["eef_pos"]
                self.lift_xy = s["eef_pos"][:2].copy()
                self._set("lift")
            return self._goto(s, target, self.grasp_rot, 1.0, env)
        if self.phase == "lift":
            if self.phase_steps > 6 and s["grasped"][0] < 0.5:
                self._set("release")  # missed: open, rise, try again
            target = np.array([*self.lift_xy, s["table_height"][0] + self.p.lift_height])
            done = abs(target[2] - s["eef_pos"][2]) < 0.01
            if done and self.phase_steps > 3:
                self._set("lifted")
            return self._goto(s, target, self.grasp_rot, 1.0, env)
        if self.phase == "release":
            target = s["eef_pos"] + np.array([0.0, 0.0, 0.05])
            if self.phase_steps > 10:
                self.retries += 1
                self._set("approach")
            return self._goto(s, target, self.grasp_rot, -1.0, env)
        return None

    def _after_lift(self, s: dict, env) -> np.ndarray:
        """Lift: hold the cube up (the env ends the episode on success)."""
        target = np.array([*self.lift_xy, s["table_height"][0] + self.p.lift_height])
        if s["grasped"][0] < 0.5 and self.phase_steps > 3:
            self._set("release")
        return self._goto(s, target, self.grasp_rot, 1.0, env)


@register_expert
class RobosuiteLiftExpert(_CubeExpert):
    """Pick the cube and lift it above the table (success: cube > table + 4 cm)."""

    tasks = (("robosuite", "Lift"),)
    pick = "cube"


@register_expert
class RobosuiteStackExpert(_CubeExpert):
    """Pick cube A, carry it above cube B, lower it onto B, open and back off."""

    tasks = (("robosuite", "Stack"),)
    pick = "cubeA"

    def _neighbour(self, s: dict) -> np.ndarray | None:
        d = s["cubeB_pos"][:2] - s["cubeA_pos"][:2]
        return d if np.linalg.norm(d) < 0.10 else None

    def _after_lift(self, s: dict, env) -> np.ndarray:
        a, b = s["cubeA_pos"], s["cubeB_pos"]
        rest_z = b[2] + s["cubeB_half_size"][2] + s["cubeA_half_size"][2]  # A's centre resting on B
        # eef target that puts A's centre over B's, with the grasp offset measured at pick time
        eef_over_b = b - self.grasp_rel
        holding = s["grasped"][0] > 0.5
        if self.phase in ("lifted", "carry", "lower") and not holding and self.phase_steps > 3:
            self._set("release")
            return self._goto(s, s["eef_pos"], self.grasp_rot, -1.0, env)
        if self.phase in ("lifted", "carry"):
            if self.phase == "lifted":
                self._set("carry")
            z = max(rest_z - self.grasp_rel[2] + self.p.place_clearance, s["eef_pos"][2] - 0.01)
            target = np.array([*eef_over_b[:2], z])
            if np.linalg.norm(a[:2] - b[:2]) < 0.006 and self.phase_steps > 5 or self.phase_steps > 100:
                self._set("lower")
            return self._goto(s, target, self.grasp_rot, 1.0, env)
        if self.phase == "lower":
            target = np.array([*eef_over_b[:2], rest_z - self.grasp_rel[2] + 0.003])
            if a[2] - rest_z < 0.006 or self.phase_steps > 40:
                self._set("open")
            return self._goto(s, target, self.grasp_rot, 1.0, env)
        if self.phase == "open":
            if self.phase_steps > 8:
                self._set("retreat")
            return self._goto(s, s["eef_pos"], self.grasp_rot, -1.0, env)
        # retreat: rise with the gripper open; if A fell off B, start over
        if a[2] - rest_z < -0.02 and self.phase_steps > 10:
            self.retries += 1
            self._set("approach")
        target = np.array([*s["eef_pos"][:2], rest_z + 0.08])
        return self._goto(s, target, self.grasp_rot, -1.0, env)
