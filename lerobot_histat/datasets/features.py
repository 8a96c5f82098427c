"""Env observation <-> LeRobotDataset feature helpers, shared by the recorder and the HDF5 converter.

Our env types follow LeRobot's gym convention (``agent_pos``, ``environment_state``, ``pixels``), so a
recorded frame maps onto dataset keys exactly as ``lerobot.envs.utils.preprocess_observation`` maps a
live observation onto policy inputs:

=====================================  =========================================
env observation                        dataset feature
=====================================  =========================================
``agent_pos``                          ``observation.state``
``environment_state``                  ``observation.environment_state``
``pixels[<cam>]`` (uint8 HxWx3)        ``observation.images.<cam>``
``pixels[<cam>_depth]`` or             ``observation.images.<cam>_depth``
``pixels/<cam>_depth`` (uint8 HxWx1)   (repeated to 3 channels, see below)
=====================================  =========================================

Depth is stored as an ordinary 3-channel uint8 image (the single channel repeated). Why: a plain RGB
image/video stream is what every LeRobot reader, video encoder and image transform handles; the
env's own uint8 depth scaling (documented by each env type) is kept unchanged, so channel 0 of the
stored image equals the env's depth value.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

#: Keys LeRobot adds to every dataset by itself; never part of a recorder's own feature dict.
DEFAULT_FEATURE_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def flatten_pixels(obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """All camera images of one observation as ``{name: uint8 HxWxC}``.

    Accepts both spellings of the shared convention: a ``pixels`` dict (``{cam: img}``, possibly
    holding ``<cam>_depth`` entries) and flat top-level keys ``pixels/<name>``.
    """
    images: dict[str, np.ndarray] = {}
    pixels = obs.get("pixels")
    if isinstance(pixels, Mapping):
        images.update({str(k): np.asarray(v) for k, v in pixels.items()})
    elif pixels is not None:
        images["top"] = np.asarray(pixels)  # single-camera LeRobot envs (pusht) use a bare array
    for key, value in obs.items():
        if key.startswith("pixels/"):
            images[key.removeprefix("pixels/")] = np.asarray(value)
    return images


def to_rgb_uint8(name: str, image: np.ndarray) -> np.ndarray:
    """An HxWx3 uint8 image from an HxW, HxWx1 or HxWx3 uint8 one (depth gets its channel repeated)."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(
            f"camera image {name!r} has dtype {image.dtype}; the recorder expects uint8 images "
            "(RGB 0..255 and depth already scaled to uint8 by the env, as the shared env convention says)"
        )
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[-1] not in (1, 3):
        raise ValueError(f"camera image {name!r} has shape {image.shape}; expected HxW, HxWx1 or HxWx3")
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    return image


def _vector_feature(value: np.ndarray, names: list[str] | None, prefix: str) -> dict:
    value = np.asarray(value)
    if value.ndim != 1:
        raise ValueError(f"{prefix} must be a 1-d vector, got shape {value.shape}")
    n = int(value.shape[0])
    if names is None or len(names) != n:
        names = [f"{prefix}_{i}" for i in range(n)]
    return {"dtype": "float32", "shape": (n,), "names": list(names)}


def features_from_observation(
    obs: Mapping[str, Any],
    action_dim: int,
    use_videos: bool,
    state_names: list[str] | None = None,
    env_state_names: list[str] | None = None,
    action_names: list[str] | None = None,
) -> dict[str, dict]:
    """LeRobot dataset features for one LeRobot-convention observation and a flat action vector."""
    if "agent_pos" not in obs:
        raise ValueError(
            f"observation has keys {sorted(obs)}; the recorder needs 'agent_pos' (LeRobot env convention)"
        )
    features: dict[str, dict] = {OBS_STATE: _vector_feature(obs["agent_pos"], state_names, "state")}
    if "environment_state" in obs:
        features[OBS_ENV_STATE] = _vector_feature(obs["environment_state"], env_state_names, "env_state")
    for name, image in flatten_pixels(obs).items():
        h, w, c = to_rgb_uint8(name, image).shape
        features[f"{OBS_IMAGES}.{name}"] = {
            "dtype": "video" if use_videos else "image",
            "shape": (h, w, c),
            "names": ["height", "width", "channels"],
        }
    if action_names is None or len(action_names) != action_dim:
        action_names = [f"action_{i}" for i in range(action_dim)]
    features[ACTION] = {"dtype": "float32", "shape": (int(action_dim),), "names": list(action_names)}
    return features


def observation_to_frame(obs: Mapping[str, Any], features: Mapping[str, dict]) -> dict[str, np.ndarray]:
    """The dataset frame (without ``action`` and ``task``) for one observation."""
    frame: dict[str, np.ndarray] = {OBS_STATE: np.asarray(obs["agent_pos"], dtype=np.float32)}
    if OBS_ENV_STATE in features:
        frame[OBS_ENV_STATE] = np.asarray(obs["environment_state"], dtype=np.float32)
    for name, image in flatten_pixels(obs).items():
        key = f"{OBS_IMAGES}.{name}"
        if key in features:
            frame[key] = to_rgb_uint8(name, image)
    return frame


def _comparable(ft: Mapping[str, Any]) -> tuple:
    # 'info' holds video-encoder details filled in after the first episode; 'names' are labels only.
    dtype = ft.get("dtype")
    dtype = "visual" if dtype in ("image", "video") else dtype
    return dtype, tuple(ft.get("shape", ()))


def feature_differences(
    existing: Mapping[str, dict], new: Mapping[str, dict], labels: tuple[str, str] = ("existing", "new")
) -> list[str]:
    """Human-readable differences between an existing dataset's features and the ones to be written.

    Image vs video storage counts as the same feature (LeRobot reads both); LeRobot's default columns
    are ignored.
    """
    existing = {k: v for k, v in existing.items() if k not in DEFAULT_FEATURE_KEYS}
    new = {k: v for k, v in new.items() if k not in DEFAULT_FEATURE_KEYS}
    a_name, b_name = labels
    diffs = [f"{k!r} only in {a_name}" for k in sorted(set(existing) - set(new))]
    diffs += [f"{k!r} only in {b_name}" for k in sorted(set(new) - set(existing))]
    for key in sorted(set(existing) & set(new)):
        a, b = _comparable(existing[key]), _comparable(new[key])
        if a != b:
            diffs.append(f"{key!r}: dtype/shape {a} in {a_name}, {b} in {b_name}")
    return diffs
