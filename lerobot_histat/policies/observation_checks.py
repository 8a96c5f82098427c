"""Does an observation match the features a policy was trained on? One check, one error class, for every place
that asks: the ``icrt_histat`` pre-processor (before normalisation), its observation encoder (a hand-made batch)
and ``act_histat``'s ``select_action``/``forward``. Errors name the feature, both shapes and the fix."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["ObservationMismatchError", "check_observation"]


class ObservationMismatchError(ValueError):
    """An observation does not match the features the policy was trained on."""


def _what(shape: Sequence[int]) -> str:
    return "camera" if len(shape) == 3 else "feature"


def _shape_hint(want: tuple[int, ...]) -> str:
    if len(want) == 3:
        return (f": render/resize the camera to {want[1]}x{want[2]} (lerobot-eval: --env.observation_height/"
                "--env.observation_width) or retrain at this size")
    return ("; this env's observation differs from the training data's: evaluate on the env the checkpoint was "
            "trained on (--env.obs_type, the robot and task), or train on data recorded in this env")


def check_observation(features: Mapping[str, Sequence[int]], obs: Mapping, *, lead: int | None = None,
                      unknown_keys: bool = False, ignored: Sequence[str] = ()) -> tuple[int, ...] | None:
    """Check ``obs`` against ``features`` (``{key: per-step shape}``).

    ``lead``: the number of leading (batch, time) dimensions every key must have, which must then agree across
    keys (returned); ``None``: any leading dimensions, compared on the trailing ones only. ``unknown_keys``: also
    refuse ``observation.*`` keys the policy never saw (at inference; training batches carry extra columns),
    except ``ignored`` ones, which the policy leaves out on purpose (``--policy.use_env_state=false``).
    """
    lead_shape = None
    for key, shape in features.items():
        want = tuple(int(s) for s in shape)
        if key not in obs:
            raise ObservationMismatchError(
                f"the observation has no {key!r} (a {_what(want)} the policy was trained on; its inputs: "
                f"{sorted(features)}, got {sorted(k for k in obs if k.startswith('observation.'))}). Evaluate on "
                "the env/cameras the checkpoint was trained with (e.g. --env.obs_type / --env.camera_names), or "
                "train on data from this env"
            )
        got = tuple(np.shape(obs[key]))
        n = len(got) - len(want) if lead is None else lead
        if n < 0 or got[n:] != want:
            raise ObservationMismatchError(
                f"{key!r} has shape {got[n:] if n >= 0 else got} per step but the policy was trained with "
                f"{want}{_shape_hint(want)}"
            )
        if lead is not None:
            if lead_shape is None:
                lead_shape = got[:n]
            elif got[:n] != lead_shape:
                raise ObservationMismatchError(
                    f"{key!r} has leading (batch, time) shape {got[:n]}, the other features {lead_shape}: give every "
                    "feature the same batch and time dimensions"
                )
    if unknown_keys:
        extra = sorted(k for k in obs if k.startswith("observation.") and k not in features
                       and k not in ignored and not k.endswith("_is_pad"))
        if extra:
            raise ObservationMismatchError(
                f"the observation carries {extra}, which the policy never saw in training (its inputs: "
                f"{sorted(features)}). Evaluate on the env the checkpoint was trained on, drop or rename the key "
                "(lerobot-eval --rename_map), or train with it"
            )
    return lead_shape
