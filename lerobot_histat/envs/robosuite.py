"""``--env.type=robosuite``: robosuite (MuJoCo) manipulation tasks as a LeRobot env type.

The paper records its pick-cube and stack-cube tasks with a UR5e in RoboCasa, which is built on
robosuite; robosuite's own ``Lift`` and ``Stack`` are those two tasks without the kitchen assets
(which cannot be fetched here). Any other registered robosuite single-arm task can be named too,
for users who bring their own demonstrations (there are scripted experts only for Lift and Stack).

Observation, in LeRobot's convention (``lerobot.envs.utils.preprocess_observation`` maps
``agent_pos`` -> ``observation.state``, ``environment_state`` -> ``observation.environment_state``,
``pixels/<cam>`` -> ``observation.images.<cam>``):

* ``agent_pos`` float32 = ``[eef_pos (3), eef_quat (4, xyzw, robosuite's ``robot0_eef_quat``),
  gripper_qpos (G), joint_pos (J)]``; Panda: G=2, J=7 -> 16-d; UR5e: G=6, J=6 -> 19-d.
* ``environment_state`` float32 = robosuite's ``object-state`` observable (object poses and
  gripper-to-object vectors; Lift 10-d, Stack 23-d), privileged like pusht's / aloha's.
* ``pixels`` (``obs_type="pixels_agent_pos"`` only): ``{cam: uint8 HxWx3}``, upright (robosuite
  renders with OpenGL's bottom-left origin; we flip). With ``use_depth`` also
  ``{f"{cam}_depth": uint8 HxWx3}``: metric depth clipped to ``[0, depth_max_m]`` and scaled to
  0..255, the one channel repeated three times so that it can be stored as video and fed to
  RGB backbones (ResNet) unchanged. ``metric = value / 255 * depth_max_m``.

Action: robosuite's own action vector, Box(-1, 1). With the default ``control_mode="OSC_POSE"``
that is 7-d: a delta end-effector position (x 0.05 m) and axis-angle rotation (x 0.5 rad) in the
robot-base frame, then the gripper (-1 open, +1 close).

``info["is_success"]`` is ``env._check_success()`` after every step; an episode terminates on
success (``terminate_on_success``) and is truncated after ``episode_length`` steps.

robosuite is imported lazily (inside functions) so that registering this env type with LeRobot
costs nothing; only Lift/Stack dimensions are known without importing it, other tasks are probed
once by building the env.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces
from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_histat.envs.base import OBS_TYPES, SimEnv, SimEnvConfigMixin, check_choice, name_list
from lerobot_histat.envs.base import depth_to_uint8, import_simulator

logger = logging.getLogger(__name__)

#: Robots we support, with (gripper qpos dims, arm joints) -> agent_pos = 3 + 4 + G + J.
ROBOT_DIMS: dict[str, tuple[int, int]] = {"Panda": (2, 7), "UR5e": (6, 6)}
#: Part controllers for the arm (robosuite's ``ALL_PART_CONTROLLERS`` minus torque control).
CONTROL_MODES: tuple[str, ...] = ("OSC_POSE", "OSC_POSITION", "IK_POSE", "JOINT_POSITION", "JOINT_VELOCITY")
#: Seed of numpy's global RNG while robosuite builds the model (see RobosuiteEnv._build).
BUILD_SEED = 0
#: Robots (of ours) that robosuite's IK_POSE controller supports.
IK_ROBOTS: tuple[str, ...] = ("Panda",)
#: Cameras of robosuite's table-top arena with a single robot (checked again on the built model).
TABLETOP_CAMERAS: tuple[str, ...] = (
    "frontview",
    "birdview",
    "agentview",
    "sideview",
    "robot0_robotview",
    "robot0_eye_in_hand",
)
#: Size of robosuite's ``object-state`` for the tasks we know without building the env.
KNOWN_OBJECT_STATE_DIMS: dict[str, int] = {"Lift": 10, "Stack": 23}
#: Default horizons (control steps at 20 Hz) when ``episode_length`` is not given.
DEFAULT_EPISODE_LENGTHS: dict[str, int] = {"Lift": 200, "Stack": 300}
FALLBACK_EPISODE_LENGTH = 500
TASK_DESCRIPTIONS: dict[str, str] = {
    "Lift": "pick up the red cube and lift it",
    "Stack": "pick up the red cube and stack it on the green cube",
    "Door": "open the door",
    "Wipe": "wipe the markings off the table",
    "ToolHang": "hang the tool on the stand",
    "PickPlace": "put each object into its bin",
    "PickPlaceCan": "put the can into its bin",
    "PickPlaceMilk": "put the milk carton into its bin",
    "PickPlaceBread": "put the bread into its bin",
    "PickPlaceCereal": "put the cereal box into its bin",
    "NutAssembly": "fit each nut onto its peg",
    "NutAssemblySquare": "fit the square nut onto the square peg",
    "NutAssemblyRound": "fit the round nut onto the round peg",
}
ACTION_DIMS_BY_MODE = {"OSC_POSE": 6, "IK_POSE": 6, "OSC_POSITION": 3}  # joint modes: J


def _robosuite():
    """Import robosuite with an offscreen GL backend chosen (EGL unless the user set one)."""
    # MuJoCo picks its GL backend when first imported; EGL works without a GPU through Mesa's software
    # rasteriser, and on GPU machines with the vendor driver. OSMesa is the fallback.
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    # robosuite logs a warning about a missing private macro file at import; it is harmless.
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    return import_simulator("robosuite", "robosuite")


def registered_tasks() -> list[str]:
    """Names of robosuite's registered single-arm environments."""
    robosuite = _robosuite()
    return sorted(t for t in robosuite.ALL_ENVIRONMENTS if not t.startswith("TwoArm"))


def validate_task(task: str) -> None:
    if task in KNOWN_OBJECT_STATE_DIMS:
        return
    tasks = registered_tasks()
    if task not in tasks:
        raise ValueError(
            f"unknown robosuite task {task!r}; valid choices: {', '.join(tasks)} "
            "(scripted experts exist for Lift and Stack; two-arm tasks are not supported)"
        )


@functools.lru_cache(maxsize=32)
def probe_object_state_dim(task: str, robot: str) -> int:
    """Build a state-only env once to read the size of its ``object-state`` observable."""
    robosuite = _robosuite()
    env = robosuite.make(
        task,
        robots=robot,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        ignore_done=True,
        hard_reset=False,
    )
    try:
        return int(env.reset()["object-state"].shape[0])
    finally:
        env.close()


def controller_config(robot: str, control_mode: str) -> dict:
    """robosuite composite controller config: the robot's default with the arm's part controller
    replaced by ``control_mode`` (robosuite 1.5 moved controllers into composite configs)."""
    import copy

    _robosuite()
    from robosuite.controllers import load_composite_controller_config, load_part_controller_config

    cfg = load_composite_controller_config(robot=robot)  # body_parts: {"right": <arm part config>}
    if control_mode != "OSC_POSE":  # OSC_POSE is already the default of Panda's and UR5e's configs
        arm = copy.deepcopy(cfg["body_parts"]["right"])
        part = load_part_controller_config(default_controller=control_mode)
        part["gripper"] = arm.get("gripper", {"type": "GRIP"})
        cfg["body_parts"]["right"] = part
    return cfg


@contextlib.contextmanager
def _seeded_global_numpy(seed: int):
    """robosuite 1.5 samples object placements and joint noise from numpy's *global* RNG; seed it
    for the reset and restore it afterwards so that we do not perturb anyone else's randomness."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


@EnvConfig.register_subclass("robosuite")
@dataclass
class RobosuiteEnvConfig(SimEnvConfigMixin, EnvConfig):
    """robosuite task as a LeRobot env (``--env.type=robosuite --env.task=Lift --env.robot=UR5e``)."""

    task: str = "Lift"
    robot: str = "Panda"
    fps: int = 20  # robosuite's control frequency
    episode_length: int | None = None  # None: 200 for Lift, 300 for Stack, 500 otherwise
    obs_type: str = "pixels_agent_pos"  # "state" | "pixels_agent_pos"
    camera_names: list[str] = field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    observation_height: int = 64
    observation_width: int = 64
    use_depth: bool = False
    depth_max_m: float = 2.0  # depth images map [0, depth_max_m] metres to 0..255
    control_mode: str = "OSC_POSE"
    render_size: int = 256  # square frames from env.render() (videos)
    render_camera: str = "frontview"
    render_mode: str = "rgb_array"
    terminate_on_success: bool = True
    hard_reset: bool = False  # rebuild the MuJoCo model on every reset (slower; re-samples cube sizes)
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        check_choice("robot", self.robot, ROBOT_DIMS)
        check_choice("control_mode", self.control_mode, CONTROL_MODES)
        if self.control_mode == "IK_POSE" and self.robot not in IK_ROBOTS:
            valid = [m for m in CONTROL_MODES if m != "IK_POSE"]
            raise ValueError(
                f"robosuite's IK_POSE controller does not support {self.robot}; valid choices: {', '.join(valid)}"
            )
        check_choice("obs_type", self.obs_type, OBS_TYPES)
        self.camera_names = name_list(self.camera_names)
        validate_task(self.task)
        if self.task in KNOWN_OBJECT_STATE_DIMS:  # other tasks' cameras are checked on the built model
            self.check_cameras(TABLETOP_CAMERAS)
        if self.obs_type == "pixels_agent_pos" and not self.camera_names:
            raise ValueError("obs_type='pixels_agent_pos' needs at least one camera in camera_names")
        if self.episode_length is None:
            self.episode_length = DEFAULT_EPISODE_LENGTHS.get(self.task, FALLBACK_EPISODE_LENGTH)
        for name in ("episode_length", "observation_height", "observation_width", "render_size", "fps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.depth_max_m <= 0:
            raise ValueError(f"depth_max_m must be > 0 (metres), got {self.depth_max_m}")

        self.declare_features(self.action_dim, self.agent_pos_dim, self.object_state_dim)

    def check_cameras(self, valid: tuple[str, ...] | list[str]) -> None:
        """``ValueError`` naming the valid cameras unless every camera (and the render camera) is one."""
        bad = [c for c in self.camera_names + [self.render_camera] if c not in valid]
        if bad:
            raise ValueError(
                f"unknown camera(s) {bad} for robosuite task {self.task!r}; valid choices: {', '.join(valid)}"
            )

    @property
    def agent_pos_dim(self) -> int:
        gripper_dims, joints = ROBOT_DIMS[self.robot]
        return 3 + 4 + gripper_dims + joints

    @property
    def action_dim(self) -> int:
        _, joints = ROBOT_DIMS[self.robot]
        return ACTION_DIMS_BY_MODE.get(self.control_mode, joints) + 1  # + gripper

    @property
    def object_state_dim(self) -> int:
        if self.task in KNOWN_OBJECT_STATE_DIMS:
            return KNOWN_OBJECT_STATE_DIMS[self.task]
        return probe_object_state_dim(self.task, self.robot)

    @property
    def task_description(self) -> str:
        return TASK_DESCRIPTIONS.get(self.task, f"solve the robosuite {self.task} task")

    @property
    def gym_kwargs(self) -> dict:
        return {"render_mode": self.render_mode, "max_episode_steps": self.episode_length}

    def make_single_env(self, render_mode: str | None = "rgb_array") -> RobosuiteEnv:
        """One LeRobot-convention env (not vectorised) for recorders and scripted experts."""
        return RobosuiteEnv(self, render_mode=render_mode)


class RobosuiteEnv(SimEnv):
    """One robosuite env behind LeRobot's observation / info conventions (see module docstring).

    The simulator is built on first use (reset/step/render), so that vector-env workers create
    their own GL contexts.
    """

    def __init__(self, cfg: RobosuiteEnvConfig, render_mode: str | None = "rgb_array"):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        action_space = spaces.Box(-1.0, 1.0, shape=(cfg.action_dim,), dtype=np.float32)
        super().__init__(cfg, cfg.task_description, render_mode, cfg.agent_pos_dim, cfg.object_state_dim,
                         action_space)
        self._env: Any = None

    # -- simulator -------------------------------------------------------------------------
    @property
    def sim_env(self):
        """The underlying robosuite env (built on first access)."""
        if self._env is None:
            self._env = self._build()
        return self._env

    def _build(self):
        cfg = self.cfg
        robosuite = _robosuite()
        pixels = cfg.obs_type == "pixels_agent_pos"
        kwargs: dict[str, Any] = dict(
            robots=cfg.robot,
            controller_configs=controller_config(cfg.robot, cfg.control_mode),
            has_renderer=False,
            has_offscreen_renderer=pixels or self.render_mode == "rgb_array",
            use_camera_obs=pixels,
            use_object_obs=True,
            reward_shaping=True,
            control_freq=cfg.fps,
            horizon=cfg.episode_length,
            ignore_done=True,  # we count steps ourselves (truncation) and end on success
            # hard_reset=True rebuilds the model every reset (re-drawing model-level randomness such
            # as Lift's cube size); that is slow, so it is off by default.
            hard_reset=cfg.hard_reset,
        )
        if pixels:
            kwargs.update(
                camera_names=list(cfg.camera_names),
                camera_heights=cfg.observation_height,
                camera_widths=cfg.observation_width,
                camera_depths=cfg.use_depth,
            )
        try:
            # Model-level randomness (e.g. Lift's cube size) is drawn from numpy's global RNG when
            # the model is built: seed it so that every process builds the same scene model and a
            # reset seed means the same episode everywhere.
            with _seeded_global_numpy(BUILD_SEED):
                env = robosuite.make(cfg.task, **kwargs)
        except Exception as e:  # robosuite raises bare errors for unknown cameras, GL failures, ...
            if "camera" in str(e).lower() or "GL" in str(e) or "EGL" in str(e):
                raise RuntimeError(
                    f"could not build robosuite {cfg.task!r} with cameras {cfg.camera_names}: {e}. "
                    "If this is a GL error: set MUJOCO_GL=egl (needs libegl1 + libegl-mesa0) or "
                    "MUJOCO_GL=osmesa (needs libosmesa6); see scripts/setup_system.sh."
                ) from e
            raise
        if env.action_dim != cfg.action_dim:  # our static table disagrees with robosuite: say so
            env.close()
            raise RuntimeError(
                f"robosuite {cfg.task}/{cfg.robot} with {cfg.control_mode} has {env.action_dim}-d actions, "
                f"expected {cfg.action_dim}; this control mode is not supported for this robot"
            )
        valid = tuple(env.sim.model.camera_names)
        try:
            cfg.check_cameras(valid)
        except ValueError:
            env.close()
            raise
        return env

    # -- LeRobot observation ---------------------------------------------------------------
    def _format_obs(self, raw: dict) -> dict:
        cfg = self.cfg
        agent_pos = np.concatenate(
            [raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"], raw["robot0_joint_pos"]]
        ).astype(np.float32)
        obs = {"agent_pos": agent_pos, "environment_state": raw["object-state"].astype(np.float32)}
        if cfg.obs_type == "pixels_agent_pos":
            pixels = {}
            for cam in cfg.camera_names:
                # OpenGL's origin is bottom-left: flip rows so that images are upright.
                pixels[cam] = np.ascontiguousarray(raw[f"{cam}_image"][::-1])
                if cfg.use_depth:
                    pixels[f"{cam}_depth"] = self._depth_image(raw[f"{cam}_depth"][::-1])
            obs["pixels"] = pixels
        return obs

    def _depth_image(self, normalised: np.ndarray) -> np.ndarray:
        """robosuite's normalised [0, 1] depth buffer -> metres -> our uint8 depth image."""
        from robosuite.utils.camera_utils import get_real_depth_map

        metres = get_real_depth_map(self.sim_env.sim, np.clip(normalised, 0.0, 1.0))
        return depth_to_uint8(metres, self.cfg.depth_max_m)

    # -- gym API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        env = self.sim_env
        # Derive robosuite's (global-numpy) sampling seed from gym's np_random: a given reset seed
        # always gives the same scene, and unseeded resets continue that sequence.
        with _seeded_global_numpy(int(self.np_random.integers(2**31 - 1))):
            raw = env.reset()
        self._start_episode()
        return self._format_obs(raw), {"is_success": False}

    def step(self, action: np.ndarray):
        if self._env is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"action has shape {action.shape}, expected {self.action_space.shape} "
                f"({self.cfg.control_mode} for {self.cfg.robot})"
            )
        raw, reward, _, _ = self._env.step(np.clip(action, -1.0, 1.0))
        success = bool(self._env._check_success())
        terminated, truncated = self._end_of_step(success)
        info = {"is_success": success}
        return self._format_obs(raw), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        size = self.cfg.render_size
        frame = self.sim_env.sim.render(width=size, height=size, camera_name=self.cfg.render_camera)
        return np.ascontiguousarray(frame[::-1])

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    # -- feature names (dataset metadata; the recorder reads these when present) -------------
    @property
    def agent_pos_names(self) -> list[str]:
        gripper_dims, joints = ROBOT_DIMS[self.cfg.robot]
        return (
            [f"eef_pos_{a}" for a in "xyz"]
            + [f"eef_quat_{a}" for a in "xyzw"]
            + [f"gripper_qpos_{i}" for i in range(gripper_dims)]
            + [f"joint_pos_{i}" for i in range(joints)]
        )

    @property
    def action_names(self) -> list[str]:
        mode = self.cfg.control_mode
        if mode in ("OSC_POSE", "IK_POSE"):
            arm = ["dx", "dy", "dz", "drx", "dry", "drz"]
        elif mode == "OSC_POSITION":
            arm = ["dx", "dy", "dz"]
        else:
            arm = [f"joint_{i}" for i in range(ROBOT_DIMS[self.cfg.robot][1])]
        return arm + ["gripper"]

    @property
    def environment_state_names(self) -> list[str] | None:
        """Names of the ``object-state`` entries, from robosuite's active object observables."""
        env = self.sim_env
        names: list[str] = []
        for name, obs in env._observables.items():
            if obs.modality == "object" and obs.is_enabled() and obs.is_active():
                dim = int(np.prod(np.shape(obs.obs))) if obs.obs is not None else 0
                names += [f"{name}_{i}" for i in range(dim)]
        return names if len(names) == self.cfg.object_state_dim else None

    # -- privileged state for scripted experts ----------------------------------------------
    def _finger_axis(self) -> np.ndarray:
        """World-frame unit vector from the left to the right finger pad (the closing direction)."""
        env = self._env
        gripper = env.robots[0].gripper["right"]
        pads = [gripper.important_geoms[k][0] for k in ("left_fingerpad", "right_fingerpad")]
        left, right = (np.array(env.sim.data.geom_xpos[env.sim.model.geom_name2id(g)]) for g in pads)
        return (right - left) / max(np.linalg.norm(right - left), 1e-9)

    def privileged_state(self) -> dict[str, np.ndarray]:
        """World-frame simulator state for scripted experts (never part of a policy input).

        Keys: ``eef_pos`` (3), ``eef_quat`` (4, xyzw; the controller's grip site), ``base_pos`` (3),
        ``base_quat`` (4, xyzw; frame of OSC deltas), ``gripper_qpos``, ``table_height`` (1),
        ``finger_axis`` (3, unit vector between the finger pads: the closing direction), and
        per task: Lift ``cube_pos``/``cube_quat``/``cube_half_size`` and ``grasped`` (1, 0/1);
        Stack ``cubeA_*``/``cubeB_*`` and ``grasped`` (cube A held).
        """
        if self._env is None:
            raise RuntimeError("call reset() before privileged_state()")
        import robosuite.utils.transform_utils as T

        env = self._env
        robot = env.robots[0]
        data = env.sim.data
        site = robot.eef_site_id["right"]
        base_body = env.sim.model.body_name2id(robot.robot_model.root_body)
        state: dict[str, np.ndarray] = {
            "eef_pos": np.array(data.site_xpos[site]),
            "eef_quat": T.mat2quat(np.array(data.site_xmat[site]).reshape(3, 3)),
            "base_pos": np.array(data.body_xpos[base_body]),
            "base_quat": T.mat2quat(np.array(data.body_xmat[base_body]).reshape(3, 3)),
            "gripper_qpos": np.array(data.qpos[robot._ref_gripper_joint_pos_indexes["right"]]),
            "table_height": np.array([env.model.mujoco_arena.table_offset[2]]),
            "finger_axis": self._finger_axis(),
        }
        objects = {"Lift": {"cube": "cube"}, "Stack": {"cubeA": "cubeA", "cubeB": "cubeB"}}.get(self.task, {})
        for name, attr in objects.items():
            obj = getattr(env, attr)
            body = env.sim.model.body_name2id(obj.root_body)
            state[f"{name}_pos"] = np.array(data.body_xpos[body])
            state[f"{name}_quat"] = T.convert_quat(np.array(data.body_xquat[body]), to="xyzw")
            state[f"{name}_half_size"] = np.array(obj.size, dtype=np.float64)
        if objects:
            held = env.cube if self.task == "Lift" else env.cubeA
            state["grasped"] = np.array([float(env._check_grasp(gripper=robot.gripper, object_geoms=held))])
        return state
