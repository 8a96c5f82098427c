"""Scripted experts for ManiSkill3 PickCube-v1, PushCube-v1, StackCube-v1 and the CubeToZone and StackOrder
families (Panda, end-effector control).

Each expert is a small phase machine over way-points computed, every step, from
``env.privileged_state()`` (TCP pose, cube poses, goal), so it is closed-loop: a cube that slips or
moves is re-targeted, and a failed grasp is retried. Actions are for ManiSkill's normalised
``pd_ee_delta_pose`` controller (7-d: xyz delta, XYZ-Euler rotation delta, gripper; each in [-1, 1]
and scaled by the controller to +-0.1 m / +-0.1 rad per step) or ``pd_ee_delta_pos`` (4-d, no
rotation).

Variety between demonstrations comes from the ``rng`` handed to ``reset``: top speed, approach
height, grasp depth, small xy offsets, waiting times and push stand-off all change per episode, so
recorded trajectories of the same seed differ in timing and path, not only in the initial state.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from lerobot_histat.experts.base import ScriptedExpert, register_expert

logger = logging.getLogger(__name__)

POS_SCALE = 0.1  # metres per unit action (pd_ee_delta_pose / pd_ee_delta_pos normalised limits)
ROT_SCALE = 0.1  # radians per unit action
GRIPPER_OPEN, GRIPPER_CLOSED = 1.0, -1.0
SUPPORTED_CONTROL_MODES = ("pd_ee_delta_pose", "pd_ee_delta_pos")


def _quat_wxyz_to_rotation(q: np.ndarray):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def _yaw(q_wxyz: np.ndarray) -> float:
    """Heading of the frame's x axis in the world xy plane."""
    m = _quat_wxyz_to_rotation(q_wxyz).as_matrix()
    return math.atan2(m[1, 0], m[0, 0])


def _closest_symmetric_yaw(target: float, current: float, period: float = math.pi / 2) -> float:
    """The yaw equal to ``target`` modulo ``period`` (a cube's symmetry) nearest to ``current``."""
    return current + (target - current + period / 2) % period - period / 2


class ManiSkillCubeExpert(ScriptedExpert):
    """Shared motion primitives: move the TCP towards a point with a yaw, and command the gripper."""

    def __init__(self, max_retries: int = 3):
        self.max_retries = max_retries

    # -- episode set-up -----------------------------------------------------------------------------
    def reset(self, env, rng: np.random.Generator) -> None:
        mode = getattr(getattr(env, "cfg", None), "control_mode", "pd_ee_delta_pose")
        if mode not in SUPPORTED_CONTROL_MODES:
            raise ValueError(
                f"{type(self).__name__} drives end-effector deltas; control_mode {mode!r} is not supported. "
                f"Use --env.control_mode one of {SUPPORTED_CONTROL_MODES}."
            )
        self.use_rotation = mode == "pd_ee_delta_pose"
        self.action_dim = int(np.prod(env.action_space.shape))
        self.rng = rng
        # Per-demonstration variety (why: ICRT prompts should not be copies of one trajectory).
        self.speed = float(rng.uniform(0.45, 0.9))  # cap on the position action's norm
        self.approach_height = float(rng.uniform(0.05, 0.10))
        self.grasp_dz = float(rng.uniform(-0.006, 0.002))  # TCP height relative to the cube centre
        self.xy_jitter = rng.uniform(-0.004, 0.004, size=2)
        self.grasp_wait = int(rng.integers(3, 7))
        # drawn but unused: kept so the rng stream (and thus recorded demonstrations) stays as evaluated
        self.settle_wait = int(rng.integers(2, 5))
        self.phase = "approach"
        self.phase_steps = 0
        self.retries = 0
        self.yaw_target: float | None = None

    def _set_phase(self, phase: str) -> None:
        logger.debug("%s: %s -> %s", type(self).__name__, self.phase, phase)
        self.phase = phase
        self.phase_steps = 0

    # -- low-level control --------------------------------------------------------------------------
    def _action(self, s: dict, target_pos: np.ndarray, grip: float, yaw: float | None = None,
                speed: float | None = None) -> np.ndarray:
        """Proportional step towards ``target_pos`` (norm capped at ``speed``) and ``yaw`` (TCP pointing down)."""
        speed = self.speed if speed is None else speed
        pos = (np.asarray(target_pos, np.float64) - s["tcp_pos"]) / POS_SCALE
        norm = float(np.linalg.norm(pos))
        if norm > speed:
            pos *= speed / norm
        action = np.zeros(self.action_dim, np.float32)
        action[:3] = pos
        if self.use_rotation:
            action[3:6] = self._rotation_action(s["tcp_quat"], yaw)
        action[-1] = grip
        return np.clip(action, -1.0, 1.0)

    @staticmethod
    def _rotation_action(tcp_quat: np.ndarray, yaw: float | None) -> np.ndarray:
        """Delta rotation (XYZ Euler, normalised) taking the TCP to "pointing down with heading yaw"."""
        from scipy.spatial.transform import Rotation

        current = _quat_wxyz_to_rotation(tcp_quat)
        heading = _yaw(tcp_quat) if yaw is None else yaw
        desired = Rotation.from_euler("z", heading) * Rotation.from_euler("x", math.pi)
        # Measured on ManiSkill 3.0.1 (Panda, pd_ee_delta_pose, TCP pointing down): a positive command on
        # each axis turns the TCP *negatively* about the same world axis (+z lowers the world yaw, +x the
        # world roll), so the command is the negated world-frame error.
        err = -(desired * current.inv()).as_rotvec()
        angle = float(np.linalg.norm(err))
        if angle > ROT_SCALE:
            err *= ROT_SCALE / angle
        return Rotation.from_rotvec(err).as_euler("XYZ") / ROT_SCALE

    def _grasp_yaw(self, s: dict, cube_quat: np.ndarray) -> float:
        return _closest_symmetric_yaw(_yaw(cube_quat), _yaw(s["tcp_quat"]))

    # -- shared pick phases -----------------------------------------------------------------------------
    def _pick(self, s: dict) -> np.ndarray | None:
        """Approach, descend, close, lift. Returns an action, or ``None`` once the cube is held and lifted."""
        cube = s["cube_pos"]
        if self.phase in ("approach", "descend") or self.yaw_target is None:
            self.yaw_target = self._grasp_yaw(s, s["cube_quat"])
        above = cube + np.array([*self.xy_jitter, self.approach_height])
        grasp_at = cube + np.array([*self.xy_jitter, self.grasp_dz])
        err_xy = float(np.linalg.norm(s["tcp_pos"][:2] - above[:2]))

        if self.phase == "approach":
            yaw_ok = not self.use_rotation or abs(self.yaw_target - _yaw(s["tcp_quat"])) < 0.03
            if err_xy < 0.006 and abs(s["tcp_pos"][2] - above[2]) < 0.02 and yaw_ok:
                self._set_phase("descend")
            else:
                return self._action(s, above, GRIPPER_OPEN, self.yaw_target)
        if self.phase == "descend":
            self.phase_steps += 1
            close_enough = np.linalg.norm(s["tcp_pos"] - grasp_at) < 0.006
            # stalled a little above the target (fingers on the table): close anyway
            stalled = self.phase_steps > 20 and np.linalg.norm(s["tcp_pos"][:2] - grasp_at[:2]) < 0.008
            if close_enough or stalled:
                self._set_phase("close")
            elif np.linalg.norm(s["tcp_pos"][:2] - grasp_at[:2]) > 0.012:
                # pushed aside on the way down (a finger on the cube's edge): lift and re-approach
                return self._retry(s)
            else:
                # descend slower than we travel (why: avoid knocking the cube)
                return self._action(s, grasp_at, GRIPPER_OPEN, self.yaw_target, speed=min(self.speed, 0.5))
        if self.phase == "close":
            if self.phase_steps >= self.grasp_wait and s["gripper_opening"] < 0.043:
                if bool(s["is_grasped"]):
                    self._set_phase("lift")
                elif self.phase_steps > self.grasp_wait + 6:
                    return self._retry(s)
            self.phase_steps += 1
            return self._action(s, grasp_at, GRIPPER_CLOSED, self.yaw_target, speed=0.3)
        if self.phase == "lift" and not bool(s["is_grasped"]):
            return self._retry(s)
        return None

    def _retry(self, s: dict) -> np.ndarray:
        self.retries += 1
        if self.retries > self.max_retries:
            self._set_phase("give_up")
        else:
            logger.debug("grasp missed; retry %d", self.retries)
            self._set_phase("approach")
        up = s["tcp_pos"] + np.array([0.0, 0.0, 0.05])
        return self._action(s, up, GRIPPER_OPEN, self.yaw_target)

    def _hold(self, s: dict, grip: float) -> np.ndarray:
        return self._action(s, s["tcp_pos"], grip, self.yaw_target)


@register_expert
class PickCubeExpert(ManiSkillCubeExpert):
    """Grasp the cube (yaw-aligned top grasp) and carry it to the goal point, then hold still."""

    tasks = (("maniskill", "PickCube-v1"),)

    def act(self, env) -> np.ndarray:
        s = env.privileged_state()
        if self.phase == "give_up":
            return self._hold(s, GRIPPER_OPEN)
        action = self._pick(s)
        if action is not None:
            return action
        # Carry: move the TCP by the cube-to-goal error (closed loop on the cube, not the TCP).
        cube_to_goal = s["goal_pos"] - s["cube_pos"]
        dist = float(np.linalg.norm(cube_to_goal))
        if self.phase == "lift":
            self._set_phase("carry")
        if self.phase == "carry" and dist < 0.006:
            self._set_phase("settle")
        if self.phase == "settle":
            # near the goal: slow so the arm comes to rest (success needs a static robot)
            return self._action(s, s["tcp_pos"] + cube_to_goal, GRIPPER_CLOSED, self.yaw_target, speed=0.1)
        return self._action(s, s["tcp_pos"] + cube_to_goal, GRIPPER_CLOSED, self.yaw_target)


class CarryAndPlaceExpert(ManiSkillCubeExpert):
    """Pick the cube, carry it above a place point, lower it there, release and back off.

    Subclasses say where (:meth:`place_point`: the cube centre's resting position).
    """

    def place_point(self, s: dict) -> np.ndarray:
        raise NotImplementedError

    def retreat_height(self, s: dict) -> float:
        """TCP height to back off to after the release."""
        return float(self.place_point(s)[2]) + 0.13

    def reset(self, env, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        self.carry_height = float(rng.uniform(0.05, 0.09))  # clearance of the held cube over the place point
        self.release_wait = int(rng.integers(3, 6))

    def act(self, env) -> np.ndarray:
        return self._act_on(env.privileged_state())

    def _act_on(self, s: dict) -> np.ndarray:
        """The action for privileged state ``s`` (``cube_*`` is the cube to move)."""
        if self.phase == "give_up":
            return self._hold(s, GRIPPER_OPEN)
        if self.phase not in ("release", "retreat"):
            action = self._pick(s)
            if action is not None:
                return action
        cube, place = s["cube_pos"], self.place_point(s)
        above = place + np.array([0.0, 0.0, self.carry_height])
        tcp_offset = s["tcp_pos"] - cube  # carry the cube, not the TCP, to the way-point
        if self.phase == "lift":
            self._set_phase("carry")
        if self.phase == "carry":
            if np.linalg.norm(cube[:2] - above[:2]) < 0.005 and abs(cube[2] - above[2]) < 0.015:
                self._set_phase("lower")
            else:
                # rise first, then travel (why: do not sweep the held cube into another object)
                waypoint = above.copy()
                if cube[2] < above[2] - 0.02:
                    waypoint[:2] = cube[:2] + 0.3 * (above[:2] - cube[:2])
                return self._action(s, waypoint + tcp_offset, GRIPPER_CLOSED, self.yaw_target)
        if self.phase == "lower":
            if abs(cube[2] - place[2]) < 0.004 and np.linalg.norm(cube[:2] - place[:2]) < 0.006:
                self._set_phase("release")
            else:
                return self._action(s, place + tcp_offset, GRIPPER_CLOSED, self.yaw_target, speed=0.25)
        if self.phase == "release":
            self.phase_steps += 1
            if self.phase_steps > self.release_wait and s["gripper_opening"] > 0.06:
                self._set_phase("retreat")
            return self._hold(s, GRIPPER_OPEN)
        # retreat: straight up with an open gripper, then stay
        up = np.array([s["tcp_pos"][0], s["tcp_pos"][1], self.retreat_height(s)])
        return self._action(s, up, GRIPPER_OPEN, self.yaw_target, speed=0.3)


@register_expert
class StackCubeExpert(CarryAndPlaceExpert):
    """Pick the red cube, carry it above the green cube, lower it on top, release and back off."""

    tasks = (("maniskill", "StackCube-v1"),)

    def place_point(self, s: dict) -> np.ndarray:
        return s["target_cube_pos"] + np.array([0.0, 0.0, 2 * float(s["cube_half_size"]) + 0.002])

    def retreat_height(self, s: dict) -> float:
        return float(s["target_cube_pos"][2]) + 0.15

    def _grasp_yaw(self, s: dict, cube_quat: np.ndarray) -> float:
        """Of the two grasp headings (cube faces), the one whose open fingers stay clear of the green cube."""
        nearest = super()._grasp_yaw(s, cube_quat)
        away = s["target_cube_pos"][:2] - s["cube_pos"][:2]
        if np.linalg.norm(away) > 0.1:  # far apart: the fingers cannot touch it
            return nearest
        away = away / np.linalg.norm(away)

        def clash(yaw: float) -> float:  # fingers open along the TCP's y axis
            return abs(float(np.dot([-math.sin(yaw), math.cos(yaw)], away)))

        other = _closest_symmetric_yaw(nearest + math.pi / 2, _yaw(s["tcp_quat"]), math.pi)
        return other if clash(other) < clash(nearest) - 0.2 else nearest


def _cube_to_zone_tasks() -> tuple[tuple[str, str], ...]:
    from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE

    return tuple(("maniskill", task) for task in CUBE_TO_ZONE.variants)


@register_expert
class CubeToZoneExpert(CarryAndPlaceExpert):
    """CubeToZone-<cube>-<zone>-v1: pick the task's cube and set it down in the centre of the task's zone.

    The env's privileged state names the task's cube and zone (``cube_pos``, ``goal_pos``); the other cubes
    stay where they are (the carry height clears them).
    """

    tasks = _cube_to_zone_tasks()

    def reset(self, env, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        self.carry_height = float(rng.uniform(0.07, 0.10))  # the held cube passes over the other cubes
        self.place_jitter = rng.uniform(-0.008, 0.008, size=2)  # where in the zone it lands

    def place_point(self, s: dict) -> np.ndarray:
        return np.array([*(s["goal_pos"][:2] + self.place_jitter), float(s["cube_half_size"]) + 0.002])


def _stack_order_tasks() -> tuple[tuple[str, str], ...]:
    from lerobot_histat.envs.families.stack_order import STACK_ORDER

    return tuple(("maniskill", task) for task in STACK_ORDER.variants)


@register_expert
class StackOrderExpert(StackCubeExpert):
    """StackOrder-<bottom>-<middle>-<top>-v1: pick the middle cube, set it on the bottom one, release, lift;
    then pick the top cube, set it on the middle one, release, back off and rest.

    Each stage is StackCube's carry-and-place with the stage's cube to move and the cube to stack it on taken
    from the env's privileged state (``cube_poses``, ``order``). Stage 2 starts once the back-off after
    stage 1 is done and the simulator sees the middle cube resting on the bottom one (``on``); if it is not (knocked
    off), stage 1 starts again.
    """

    tasks = _stack_order_tasks()

    def reset(self, env, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        self.stage = 0
        #: TCP height, above the cube stood on, the back-off between the stages rises to (then stage 2 starts)
        self.between_height = float(rng.uniform(0.08, 0.11))

    def _stage_state(self, s: dict) -> dict:
        """``s`` with ``cube_*`` the cube this stage moves and ``target_cube_*`` the cube it goes on."""
        bottom, middle, top = (int(i) for i in s["order"])
        mover, support = (middle, bottom) if self.stage == 0 else (top, middle)
        poses = s["cube_poses"]
        return dict(s, cube_pos=poses[mover, :3], cube_quat=poses[mover, 3:],
                    is_grasped=bool(s["cubes_grasped"][mover]), target_cube_pos=poses[support, :3], target_cube_quat=poses[support, 3:])

    def retreat_height(self, s: dict) -> float:
        if self.stage == 0:
            return float(s["target_cube_pos"][2]) + self.between_height
        return super().retreat_height(s)

    def act(self, env) -> np.ndarray:
        s = env.privileged_state()
        if self.stage == 0 and self.phase == "retreat":
            st = self._stage_state(s)
            if st["tcp_pos"][2] > self.retreat_height(st) - 0.01:
                bottom, middle, _ = (int(i) for i in s["order"])
                if bool(s["on"][middle, bottom]):
                    self.stage = 1
                self._set_phase("approach")  # the next stage, or this one again
                self.retries, self.yaw_target = 0, None
        return self._act_on(self._stage_state(s))


@register_expert
class PushCubeExpert(ManiSkillCubeExpert):
    """Closed gripper behind the cube, low, then push along the cube-to-goal line until inside the target."""

    tasks = (("maniskill", "PushCube-v1"),)

    def reset(self, env, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        self.standoff = float(rng.uniform(0.015, 0.03))  # gap behind the cube before pushing
        self.push_height = float(rng.uniform(0.022, 0.032))  # TCP height while pushing (higher reaches farther)
        self.stop_radius = float(rng.uniform(0.02, 0.05))  # stop once the cube is this close to the goal
        self.phase = "behind"

    def act(self, env) -> np.ndarray:
        s = env.privileged_state()
        cube, goal = s["cube_pos"], s["goal_pos"]
        half = float(s["cube_half_size"])
        to_goal = goal[:2] - cube[:2]
        dist = float(np.linalg.norm(to_goal))
        direction = to_goal / max(dist, 1e-6)
        # Fingers side by side across the push direction (a wider pusher).
        yaw = _closest_symmetric_yaw(math.atan2(direction[1], direction[0]), _yaw(s["tcp_quat"]), math.pi)
        behind_xy = cube[:2] - direction * (half + self.standoff + 0.01) + self.xy_jitter * 0.5
        behind_high = np.array([*behind_xy, self.push_height + self.approach_height])
        behind_low = np.array([*behind_xy, self.push_height])

        if self.phase == "behind":
            if np.linalg.norm(s["tcp_pos"][:2] - behind_xy) < 0.006:
                self._set_phase("lower")
            else:
                return self._action(s, behind_high, GRIPPER_CLOSED, yaw)
        if self.phase == "lower":
            if abs(s["tcp_pos"][2] - self.push_height) < 0.006:
                self._set_phase("push")
            else:
                return self._action(s, behind_low, GRIPPER_CLOSED, yaw, speed=0.5)
        if self.phase == "push":
            if dist < self.stop_radius:
                self._set_phase("done")
            else:
                # Aim the TCP at the point behind the cube's centre on the goal line, shifted forward: the
                # cube is pushed along the line while lateral drift is corrected.
                lateral = cube[:2] - direction * (half + 0.005) - s["tcp_pos"][:2]
                lateral -= direction * float(np.dot(lateral, direction))
                target = np.array([*(s["tcp_pos"][:2] + direction * 0.05 + 1.5 * lateral), self.push_height])
                if float(np.linalg.norm(s["tcp_pos"][:2] - (cube[:2] - direction * (half + 0.005)))) > 0.04:
                    self._set_phase("behind")  # lost contact far behind/aside the cube: re-approach
                return self._action(s, target, GRIPPER_CLOSED, yaw, speed=min(self.speed, 0.4))
        up = np.array([s["tcp_pos"][0], s["tcp_pos"][1], self.push_height + 0.05])
        return self._action(s, up, GRIPPER_CLOSED, yaw, speed=0.3)
