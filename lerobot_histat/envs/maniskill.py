"""ManiSkill3 as a LeRobot env type: ``--env.type=maniskill --env.task=PickCube-v1``.

    lerobot-eval --policy.path=CKPT --env.type=maniskill --env.task=PickCube-v1 --eval.n_episodes=10
    lerobot-eval ... --env.obs_type=pixels_agent_pos --env.camera_names='[base_camera,hand_camera]' \
        --env.use_depth=true --env.observation_height=128 --env.observation_width=128

Tasks: PickCube-v1, PushCube-v1, StackCube-v1 (Panda arm), and the in-context family
CubeToZone-<cube>-<zone>-v1 (``lerobot_histat/envs/families/cube_to_zone.py``: nine tasks that only a prompt
tells apart; ``info["placed"]`` says which cube rests in which zone) and StackOrder-<bottom>-<middle>-<top>-v1
(``lerobot_histat/envs/families/stack_order.py``: six tower orders; ``info["on"]`` says which cube rests on
which, ``info["stage"]`` how many stages of the env's order are done). Physics on the CPU (``physx_cpu``)
unless
torch sees a GPU (``--env.sim_backend=auto``, the default). lerobot-eval reads the task text from the
env's ``task_description`` attribute and the step limit from ``_max_episode_steps``.

Three pieces live here:

* :class:`ManiSkillEnvConfig` -- the ``EnvConfig`` subclass LeRobot's CLI parses (``lerobot-eval``,
  ``lerobot-train --env.type=maniskill``). Its ``create_envs`` builds gymnasium vector envs of
  :class:`ManiSkillLeRobotEnv`.
* :class:`ManiSkillLeRobotEnv` -- one ManiSkill env (``num_envs=1``) re-shaped to LeRobot's convention:
  numpy observations ``agent_pos`` / ``environment_state`` / ``pixels`` (``{camera: uint8 HxWx3}``),
  ``info["is_success"]`` on every step, ``render()`` -> uint8 frame, ``task_description`` attribute, and
  ``privileged_state()`` for the scripted experts.
* small task table (:data:`TASKS`) naming the objects, language description and state layout per task.

Observation layout (all float32):

* ``agent_pos`` (16): Panda joint positions (7 arm + 2 finger) then TCP position (3) and TCP
  quaternion (4, wxyz), in the world frame.
* ``environment_state``: PickCube / PushCube (10) = cube position (3), cube quaternion (4, wxyz), goal
  position (3); StackCube (14) = red cube pose (7) then green cube pose (7); CubeToZone (48) = red, green,
  blue cube poses (7 each), yellow, purple, white zone centres (3 each), then the offsets from the TCP to
  each cube and to each zone centre (3 each), the same layout for all nine tasks (``--env.task_in_state=true`` appends the task's cube and zone one-hots (6): the oracle baseline);
  StackOrder (30) = red, green, blue cube poses (7 each), then the offsets from the TCP to each cube (3 each),
  built by the scene itself (``task_in_state`` appends a cube one-hot per height, bottom first (9)).
* ``pixels/<camera>``: uint8 HxWx3 RGB at ``observation_height x observation_width``.
* ``pixels/<camera>_depth`` (when ``use_depth``): uint8 HxWx3, the camera's z-depth in metres mapped
  linearly from ``[0, depth_max_m]`` to ``[0, 255]`` (farther than ``depth_max_m`` saturates at 255) and
  repeated over 3 channels. Why 3 channels: LeRobot's video encoding and the ImageNet backbones of its
  policies expect 3-channel images, so depth then flows through every LeRobot tool unchanged.

The simulator is imported lazily (inside functions): this module is imported when LeRobot discovers our
plugin, and importing ``mani_skill`` there would slow every ``lerobot-*`` command by seconds.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_histat.envs.base import OBS_TYPES, SimEnv, SimEnvConfigMixin, check_choice, name_list
from lerobot_histat.envs.base import depth_to_uint8, import_simulator
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE, TaskVariant
from lerobot_histat.envs.families.stack_order import STACK_ORDER, StackOrderVariant

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ManiSkillTask:
    """Static facts about one supported ManiSkill task."""

    description: str
    #: names of the environment_state blocks, in order (each an object pose (7) or a position (3))
    state_blocks: tuple[tuple[str, int], ...]
    default_episode_length: int
    #: environment_state blocks that no camera shows, so a camera-only policy must keep them
    #: (``--policy.env_state_kept``): ManiSkill hides PickCube's goal marker from its cameras
    camera_hidden_blocks: tuple[str, ...] = ()
    #: ManiSkill's env id and constructor arguments when they differ from the task name (task families)
    env_id: str | None = None
    env_kwargs: tuple[tuple[str, str], ...] = ()
    #: the family variant (cube, zone) of a CubeToZone task, else None
    variant: TaskVariant | None = None
    #: a family whose scene builds its own observation (``lerobot_environment_state()``,
    #: ``lerobot_privileged_state()``): its variant, the module whose import registers ``env_id``, the
    #: ``--env.task_in_state`` values with their names, and the ``evaluate()`` keys passed on in ``info``
    scene_variant: StackOrderVariant | None = None
    scene_module: str | None = None
    task_one_hots: tuple[float, ...] = ()
    task_one_hot_names: tuple[str, ...] = ()
    info_keys: tuple[str, ...] = ()


TASKS: dict[str, ManiSkillTask] = {
    "PickCube-v1": ManiSkillTask(
        description="pick up the red cube and move it to the green goal position",
        state_blocks=(("cube_pose", 7), ("goal_pos", 3)),
        default_episode_length=100,
        camera_hidden_blocks=("goal_pos",),
    ),
    "PushCube-v1": ManiSkillTask(
        description="push the blue cube into the red and white target region",
        state_blocks=(("cube_pose", 7), ("goal_pos", 3)),
        default_episode_length=100,
    ),
    "StackCube-v1": ManiSkillTask(
        description="pick up the red cube and stack it on top of the green cube",
        state_blocks=(("cube_pose", 7), ("target_cube_pose", 7)),
        default_episode_length=200,
    ),
}
# The in-context family: nine tasks on one scene, the same observation for all from a seed. After the
# absolute poses come the gripper-to-object offsets (as ManiSkill's own ``tcp_to_obj_pos``): which cube
# the gripper is at, and which zone it is over, then read off one block instead of a difference of two.
CUBE_TO_ZONE_BLOCKS = (tuple((f"{c}_cube_pose", 7) for c in CUBE_TO_ZONE.cubes)
                       + tuple((f"{z}_zone_pos", 3) for z in CUBE_TO_ZONE.zones)
                       + tuple((f"tcp_to_{c}_cube", 3) for c in CUBE_TO_ZONE.cubes)
                       + tuple((f"tcp_to_{z}_zone", 3) for z in CUBE_TO_ZONE.zones))
for _v in CUBE_TO_ZONE.variants.values():
    TASKS[_v.task] = ManiSkillTask(
        description=_v.description, state_blocks=CUBE_TO_ZONE_BLOCKS, default_episode_length=100,
        env_id="CubeToZone-v1", env_kwargs=(("cube", _v.cube), ("zone", _v.zone)), variant=_v,
    )
# The second family: six tower orders on one scene (lerobot_histat/envs/families/stack_order.py).
for _s in STACK_ORDER.variants.values():
    TASKS[_s.task] = ManiSkillTask(
        description=_s.description, state_blocks=STACK_ORDER.state_blocks, default_episode_length=200,
        env_id="StackOrder-v1", env_kwargs=tuple(zip(("bottom", "middle", "top"), _s.order)),
        scene_variant=_s, scene_module="lerobot_histat.envs.families.stack_order_scene",
        task_one_hots=tuple(float(x) for x in STACK_ORDER.one_hots(_s)),
        task_one_hot_names=tuple(STACK_ORDER.one_hot_names), info_keys=("on", "stage", "stage_1", "stage_2"),
    )

#: cameras of ManiSkill's tabletop tasks; "hand_camera" exists on the ``panda_wristcam`` robot, which we
#: select automatically when it is asked for.
CAMERAS = ("base_camera", "hand_camera")
CONTROL_MODES = (
    "pd_ee_delta_pose",
    "pd_ee_delta_pos",
    "pd_ee_target_delta_pose",
    "pd_ee_target_delta_pos",
    "pd_joint_delta_pos",
    "pd_joint_pos",
)
SIM_BACKENDS = ("auto", "physx_cpu", "physx_cuda", "cpu", "gpu")
AGENT_POS_DIM = 16

VULKAN_HELP = (
    "ManiSkill3 (SAPIEN) needs a Vulkan device even for state observations. No usable Vulkan device "
    "was found. On a CPU-only machine install the software device lavapipe from Mesa >= 24.3 plus the "
    "loader: run `bash scripts/setup_system.sh`, or on Debian 12 `apt-get install -t bookworm-backports "
    "mesa-vulkan-drivers libvulkan1` (Debian 13: `apt-get install mesa-vulkan-drivers libvulkan1`). "
    "Check with `vulkaninfo --summary`."
)


AGENT_POS_NAMES = [f"joint_{i}" for i in range(7)] + ["finger_left", "finger_right"] + [
    f"tcp_{k}" for k in ("x", "y", "z", "qw", "qx", "qy", "qz")
]


def environment_state_names(task: str) -> list[str]:
    """e.g. ``cube_pose_x ... cube_pose_qz, goal_pos_x, goal_pos_y, goal_pos_z`` for PickCube."""
    names = []
    for block, size in TASKS[task].state_blocks:
        axes = ("x", "y", "z", "qw", "qx", "qy", "qz") if size == 7 else ("x", "y", "z")
        names += [f"{block}_{a}" for a in axes]
    return names


def state_block(state: np.ndarray, task: str, block: str) -> np.ndarray:
    """The values of one block of ``task``'s ``environment_state`` (e.g. ``red_cube_pose``: 7 values, or
    ``tcp_to_red_cube``: 3), wherever the task's layout (``state_blocks``) puts it."""
    start = 0
    for name, size in TASKS[task].state_blocks:
        if name == block:
            return state[..., start: start + size]
        start += size
    raise KeyError(f"{task}'s environment_state has no block {block!r}; it has "
                   f"{[name for name, _ in TASKS[task].state_blocks]}")


def action_names(control_mode: str) -> list[str]:
    if "joint" in control_mode:
        return [f"joint_{i}" for i in range(7)] + ["gripper"]
    if control_mode.endswith("_pos"):
        return ["dx", "dy", "dz", "gripper"]
    return ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


def resolve_sim_backend(sim_backend: str) -> str:
    """``auto`` -> ``physx_cuda`` when torch sees a GPU, else ``physx_cpu``."""
    if sim_backend != "auto":
        return sim_backend
    import torch

    return "physx_cuda" if torch.cuda.is_available() else "physx_cpu"


@EnvConfig.register_subclass("maniskill")
@dataclass
class ManiSkillEnvConfig(SimEnvConfigMixin, EnvConfig):
    """ManiSkill3 tabletop tasks with the Panda arm, in LeRobot's env convention (see module doc)."""

    task: str | None = "PickCube-v1"
    #: ManiSkill's control frequency for these tasks (simulation runs at 100 Hz; fps must divide 100)
    fps: int = 20
    #: steps before truncation; 0 = the task's default (100 for PickCube/PushCube, 200 for StackCube)
    episode_length: int = 0
    obs_type: str = "state"
    camera_names: list[str] = field(default_factory=lambda: ["base_camera"])
    observation_height: int = 64
    observation_width: int = 64
    use_depth: bool = False
    #: depth in [0, depth_max_m] metres is mapped to uint8 [0, 255]
    depth_max_m: float = 2.0
    control_mode: str = "pd_ee_delta_pose"
    render_mode: str = "rgb_array"
    #: side of the square frames ``render()`` returns (videos of lerobot-eval)
    render_size: int = 256
    sim_backend: str = "auto"
    #: end the episode as soon as the task reports success (LeRobot's pusht/aloha convention)
    terminate_on_success: bool = True
    #: ManiSkill's initial joint noise (its default); 0 gives the same robot start every episode
    robot_init_qpos_noise: float = 0.02
    #: CubeToZone and StackOrder only: append the task's one-hots to environment_state (CubeToZone: cube and
    #: zone; StackOrder: a cube per height; the oracle baseline: the task in the observation). Off by
    #: default, so the task is said only by the prompt.
    task_in_state: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_choice("ManiSkill task", self.task, TASKS)
        check_choice("obs_type", self.obs_type, OBS_TYPES)
        check_choice("control_mode", self.control_mode, CONTROL_MODES)
        check_choice("sim_backend", self.sim_backend, SIM_BACKENDS)
        self.camera_names = name_list(self.camera_names)
        for cam in self.camera_names:
            check_choice("camera", cam, CAMERAS)
        if self.obs_type == "pixels_agent_pos" and not self.camera_names:
            raise ValueError("obs_type 'pixels_agent_pos' needs at least one camera in camera_names")
        if self.fps <= 0 or 100 % self.fps:
            raise ValueError(f"fps must divide ManiSkill's 100 Hz simulation rate (e.g. 10, 20, 25), got {self.fps}")
        if min(self.observation_height, self.observation_width, self.render_size) <= 0:
            raise ValueError("observation_height, observation_width and render_size must be positive")
        if self.episode_length < 0:
            raise ValueError(f"episode_length must be >= 0 (0 = task default), got {self.episode_length}")
        if self.episode_length == 0:
            self.episode_length = TASKS[self.task].default_episode_length
        if self.task_in_state and TASKS[self.task].variant is None and not TASKS[self.task].task_one_hots:
            raise ValueError(f"--env.task_in_state=true is for the CubeToZone and StackOrder tasks (it adds "
                             f"their one-hots); task {self.task!r} has one task per scene already")
        self.declare_features(self.action_dim, AGENT_POS_DIM, self.env_state_dim)

    # -- derived facts ------------------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        if "joint" in self.control_mode:
            return 8
        return 4 if self.control_mode.endswith("_pos") else 7

    @property
    def env_state_dim(self) -> int:
        extra = 0
        if self.task_in_state:
            t = TASKS[self.task]
            extra = len(CUBE_TO_ZONE.one_hot_names) if t.variant is not None else len(t.task_one_hots)
        return sum(n for _, n in TASKS[self.task].state_blocks) + extra

    @property
    def robot_uids(self) -> str:
        return "panda_wristcam" if "hand_camera" in self.camera_names and self.image_keys else "panda"

    @property
    def maniskill_obs_mode(self) -> str:
        if not self.image_keys:
            return "none"  # we read state from the simulator ourselves; skip ManiSkill's obs work
        return "rgb+depth" if self.use_depth else "rgb"

    @property
    def gym_kwargs(self) -> dict:
        """Keyword arguments for ``gym.make(task, ...)`` of ManiSkill."""
        kwargs: dict[str, Any] = {
            "num_envs": 1,
            "obs_mode": self.maniskill_obs_mode,
            "control_mode": self.control_mode,
            "render_mode": self.render_mode,
            "sim_backend": resolve_sim_backend(self.sim_backend),
            "robot_uids": self.robot_uids,
            "robot_init_qpos_noise": self.robot_init_qpos_noise,
            "sensor_configs": {"width": self.observation_width, "height": self.observation_height},
            "human_render_camera_configs": {"width": self.render_size, "height": self.render_size},
            # our wrapper truncates; keep ManiSkill's own TimeLimit out of the way
            "max_episode_steps": self.episode_length + 1,
        }
        if self.fps != 20:
            kwargs["sim_config"] = {"sim_freq": 100, "control_freq": self.fps}
        kwargs.update(dict(TASKS[self.task].env_kwargs))
        return kwargs

    @property
    def maniskill_env_id(self) -> str:
        return TASKS[self.task].env_id or self.task

    # -- env construction ---------------------------------------------------------------------------
    def make_single_env(self, render_mode: str | None = "rgb_array") -> ManiSkillLeRobotEnv:
        """One LeRobot-convention env (not vectorised), for the recorder, experts and tests."""
        return ManiSkillLeRobotEnv(self, render_mode=render_mode)


def _np(x) -> np.ndarray:
    """ManiSkill returns batched torch tensors (batch 1, maybe on GPU): first element as numpy."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim >= 1 and x.shape[0] == 1 else x


class ManiSkillLeRobotEnv(SimEnv):
    """One ManiSkill3 env in LeRobot's observation/info convention (see the module docstring)."""

    def __init__(self, cfg: ManiSkillEnvConfig, render_mode: str | None = "rgb_array"):
        self._env = self._make_maniskill_env(cfg, render_mode)
        self.unwrapped_ms = self._env.unwrapped
        low = self._env.action_space.low
        high = self._env.action_space.high
        action_space = gym.spaces.Box(
            low=np.asarray(low, np.float32).reshape(-1)[-cfg.action_dim :],
            high=np.asarray(high, np.float32).reshape(-1)[-cfg.action_dim :],
            dtype=np.float32,
        )
        super().__init__(cfg, TASKS[cfg.task].description, render_mode, AGENT_POS_DIM, cfg.env_state_dim,
                         action_space)
        # Per-dimension names, used by the recorder for dataset feature "names".
        self.agent_pos_names = AGENT_POS_NAMES
        self.environment_state_names = environment_state_names(cfg.task)
        self.variant = TASKS[cfg.task].variant
        if cfg.task_in_state:
            self.environment_state_names += (CUBE_TO_ZONE.one_hot_names if self.variant is not None
                                             else list(TASKS[cfg.task].task_one_hot_names))
        self.action_names = action_names(cfg.control_mode)

    @staticmethod
    def _make_maniskill_env(cfg: ManiSkillEnvConfig, render_mode: str | None):
        import_simulator("mani_skill.envs", "mani-skill")  # registers the tasks with gymnasium
        if TASKS[cfg.task].variant is not None:
            import lerobot_histat.envs.families.cube_to_zone_scene  # noqa: F401  (registers CubeToZone-v1)
        if TASKS[cfg.task].scene_module:
            importlib.import_module(TASKS[cfg.task].scene_module)  # registers the family's env id

        kwargs = dict(cfg.gym_kwargs)
        kwargs["render_mode"] = render_mode
        try:
            return gym.make(cfg.maniskill_env_id, disable_env_checker=True, **kwargs)
        except RuntimeError as e:
            msg = str(e)
            if "vk::" in msg or "Vulkan" in msg or "vulkan" in msg or "render device" in msg.lower():
                raise RuntimeError(f"{VULKAN_HELP} (SAPIEN said: {msg})") from e
            raise

    # -- privileged state (scripted experts) -------------------------------------------------------
    def _objects(self):
        """(moved cube actor, goal position or target cube actor) for the task."""
        u = self.unwrapped_ms
        if self.variant is not None:
            return u.cubes[u.target_cube], u.zones[u.target_zone]
        if self.task == "PickCube-v1":
            return u.cube, u.goal_site
        if self.task == "PushCube-v1":
            return u.obj, u.goal_region
        return u.cubeA, u.cubeB

    def privileged_state(self) -> dict[str, np.ndarray]:
        """Simulator state the scripted experts read (world frame, quaternions wxyz, metres).

        Keys: ``tcp_pos``, ``tcp_quat``, ``qpos`` (9), ``gripper_opening`` (finger gap, m), ``is_grasped``,
        ``cube_pos``, ``cube_quat``, ``cube_half_size``; PickCube/PushCube add ``goal_pos``; StackCube
        adds ``target_cube_pos``, ``target_cube_quat``; CubeToZone: ``cube_*`` is the task's cube, ``goal_pos``
        its zone's centre, and ``cube_poses (3, 7)``, ``zone_pos (3, 3)`` all objects (colour order);
        StackOrder: the robot's keys and ``cube_half_size``, then the scene's own (``cube_poses``, ``cubes_grasped``,
        ``order``, ``on``: ``StackOrderEnv.lerobot_privileged_state``).
        """
        u = self.unwrapped_ms
        tcp = u.agent.tcp.pose
        qpos = _np(u.agent.robot.get_qpos()).astype(np.float32)
        if TASKS[self.task].scene_variant is not None:  # the scene says what its expert reads (StackOrder)
            out = {"tcp_pos": _np(tcp.p).astype(np.float32), "tcp_quat": _np(tcp.q).astype(np.float32),
                   "qpos": qpos, "gripper_opening": np.float32(qpos[-2:].sum()),
                   "cube_half_size": np.float32(0.02)}
            out.update({k: _np(v) for k, v in u.lerobot_privileged_state().items()})
            return out
        cube, other = self._objects()
        out = {
            "tcp_pos": _np(tcp.p).astype(np.float32),
            "tcp_quat": _np(tcp.q).astype(np.float32),
            "qpos": qpos,
            "gripper_opening": np.float32(qpos[-2:].sum()),
            "is_grasped": np.bool_(_np(u.agent.is_grasping(cube))),
            "cube_pos": _np(cube.pose.p).astype(np.float32),
            "cube_quat": _np(cube.pose.q).astype(np.float32),
            "cube_half_size": np.float32(0.02),
        }
        if self.task == "StackCube-v1":
            out["target_cube_pos"] = _np(other.pose.p).astype(np.float32)
            out["target_cube_quat"] = _np(other.pose.q).astype(np.float32)
        else:
            out["goal_pos"] = _np(other.pose.p).astype(np.float32)
        if self.variant is not None:
            out["cube_poses"] = np.stack([_np(c.pose.raw_pose) for c in u.cubes]).astype(np.float32)
            out["zone_pos"] = np.stack([_np(z.pose.p) for z in u.zones]).astype(np.float32)
        return out

    def placed(self) -> np.ndarray:
        """CubeToZone: ``(3, 3)`` bools, cube i (red, green, blue) resting released in zone j (yellow, purple,
        white); judged by the simulator, whatever the policy was asked to do."""
        if self.variant is None:
            raise ValueError(f"placed() is for the CubeToZone tasks, not {self.task!r}")
        return _np(self.unwrapped_ms.placed()).astype(bool)

    # -- observations --------------------------------------------------------------------------------
    def _observation(self, ms_obs) -> dict[str, Any]:
        s = self.privileged_state()
        agent_pos = np.concatenate([s["qpos"], s["tcp_pos"], s["tcp_quat"]]).astype(np.float32)
        if self.variant is not None:
            tcp = s["tcp_pos"][None]
            env_state = [s["cube_poses"].reshape(-1), s["zone_pos"].reshape(-1),
                         (s["cube_poses"][:, :3] - tcp).reshape(-1), (s["zone_pos"] - tcp).reshape(-1)]
            if self.cfg.task_in_state:
                env_state.append(CUBE_TO_ZONE.one_hots(self.variant))
        elif TASKS[self.task].scene_variant is not None:  # the scene builds its own state (StackOrder)
            env_state = [_np(self.unwrapped_ms.lerobot_environment_state())]
            if self.cfg.task_in_state:
                env_state.append(np.asarray(TASKS[self.task].task_one_hots, np.float32))
        elif self.task == "StackCube-v1":
            env_state = [s["cube_pos"], s["cube_quat"], s["target_cube_pos"], s["target_cube_quat"]]
        else:
            env_state = [s["cube_pos"], s["cube_quat"], s["goal_pos"]]
        obs: dict[str, Any] = {
            "agent_pos": agent_pos,
            "environment_state": np.concatenate(env_state).astype(np.float32),
        }
        if self.cfg.image_keys:
            pixels = {}
            for cam in self.cfg.camera_names:
                data = ms_obs["sensor_data"][cam]
                pixels[cam] = np.ascontiguousarray(_np(data["rgb"]).astype(np.uint8))
                if self.cfg.use_depth:  # ManiSkill's depth is int16 millimetres, HxWx1
                    metres = _np(data["depth"]).astype(np.float32) / 1000.0
                    pixels[f"{cam}_depth"] = depth_to_uint8(metres, self.cfg.depth_max_m)
            obs["pixels"] = pixels
        return obs

    # -- gym API ---------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._start_episode()
        # ManiSkill understands only its own reset options; drop LeRobot's (e.g. lerobot_new_rollout)
        ms_options = {k: v for k, v in (options or {}).items() if k in ("env_idx", "reconfigure")}
        ms_obs, ms_info = self._env.reset(seed=seed, options=ms_options)
        return self._observation(ms_obs), self._info(ms_info)

    def step(self, action):
        action = np.asarray(action, dtype=np.float32).reshape(self.action_space.shape)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains NaN/inf: {action}")
        ms_obs, reward, _terminated, _truncated, ms_info = self._env.step(action[None])
        info = self._info(ms_info)
        failed = "fail" in ms_info and bool(_np(ms_info["fail"]))
        terminated, truncated = self._end_of_step(bool(info["is_success"]), failed)
        return self._observation(ms_obs), float(_np(reward)), terminated, truncated, info

    def _info(self, ms_info: dict) -> dict[str, Any]:
        success = bool(_np(ms_info["success"])) if "success" in ms_info else False
        info: dict[str, Any] = {"is_success": success}
        if "placed" in ms_info:  # CubeToZone: which cube rests in which zone (all nine pairs)
            info["placed"] = _np(ms_info["placed"]).astype(bool)
        for key in TASKS[self.task].info_keys:  # a family scene's own keys (StackOrder: on, stage, ...)
            if key in ms_info:
                info[key] = _np(ms_info[key])
        return info

    def render(self) -> np.ndarray:
        if self.render_mode != "rgb_array":
            raise RuntimeError(
                f"render() needs render_mode='rgb_array' (got {self.render_mode!r}); "
                "build the env with cfg.make_single_env(render_mode='rgb_array')"
            )
        return np.ascontiguousarray(_np(self._env.render()).astype(np.uint8))

    def close(self) -> None:
        self._env.close()
