"""One observation token per time step from proprio/environment state and (optionally) cameras.

- State: ``observation.state`` and, when present, ``observation.environment_state`` (already normalised
  by the pre-processor) are concatenated and embedded by an MLP.
- Cameras: each ``observation.images.<cam>`` goes through its own trunk (``policies/vision_trunks.py``:
  ResNet-18 trained from scratch by default, or ManiSkill's small CNN; ``pretrained_weights`` = a LOCAL
  state_dict file, never a download). The first convolution takes the camera's channel count, so a depth
  camera (1 channel) or an RGB-D image (4 channels) works as well as RGB. Pooled features are projected
  to ``image_feature_dim``. Each distinct frame of a call is encoded once (exact; ``dedup_frames``).
- Fusion: the state embedding and all camera features are concatenated and an MLP maps them to one
  ``d_model`` token (HiST-AT/LipVQ-VAE style "encode each modality, MLP into the shared space").
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor, nn

from lerobot_histat.policies.observation_checks import ObservationMismatchError, check_observation
from lerobot_histat.policies.vision_trunks import encode_distinct_frames, make_trunk, resnet18_trunk, trunk_out_dim

logger = logging.getLogger(__name__)

__all__ = ["ObservationEncoder", "ObservationShapeError", "resnet18_trunk"]  # resnet18_trunk: vision_trunks


ObservationShapeError = ObservationMismatchError  # the name this module used to raise; kept for imports


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class ObservationInputs:
    """What both observation encoders read: ``state_dims`` (key -> size) and ``image_shapes`` (key -> C, H, W)."""

    state_dims: dict[str, int]
    image_shapes: dict[str, tuple[int, int, int]]

    @property
    def keys(self) -> list[str]:
        return list(self.state_dims) + list(self.image_shapes)

    def check(self, obs: dict[str, Tensor], lead: int) -> tuple[int, ...]:
        """Validate shapes (:func:`~lerobot_histat.policies.observation_checks.check_observation`); returns the
        leading (batch/time) shape. ``lead`` = number of leading dims."""
        return check_observation({**{k: (d,) for k, d in self.state_dims.items()}, **self.image_shapes}, obs,
                                 lead=lead)


class ObservationEncoder(ObservationInputs, nn.Module):
    """Maps a dict of per-step observation tensors ``(..., *shape)`` to tokens ``(..., d_model)``.

    Args:
        state_keys: state-like keys to concatenate (e.g. ``["observation.state",
            "observation.environment_state"]``) with their sizes.
        image_shapes: camera key -> expected ``(C, H, W)``.
    """

    def __init__(self, state_dims: dict[str, int], image_shapes: dict[str, tuple[int, int, int]], d_model: int,
                 state_hidden_dim: int = 256, image_feature_dim: int = 128, group_norm: bool = True,
                 pretrained_weights: str | None = None, backbone: str = "resnet18", dedup_frames: bool = True,
                 channels_last: bool = False):
        super().__init__()
        self.dedup_frames, self.channels_last = dedup_frames, channels_last
        if not state_dims and not image_shapes:
            raise ValueError("ObservationEncoder needs at least one state key or one camera")
        self.state_dims = dict(state_dims)
        self.image_shapes = {k: tuple(int(s) for s in v) for k, v in image_shapes.items()}
        fused = 0
        self.state_mlp = None
        if self.state_dims:
            self.state_mlp = mlp(sum(self.state_dims.values()), state_hidden_dim, state_hidden_dim)
            fused += state_hidden_dim
        # nn.ModuleDict keys cannot contain '.', so cameras are indexed by position.
        self.backbones = nn.ModuleList()
        self.image_proj = nn.ModuleList()
        for shape in self.image_shapes.values():
            self.backbones.append(make_trunk(backbone, shape[0], group_norm, pretrained_weights))
            self.image_proj.append(nn.Linear(trunk_out_dim(self.backbones[-1]), image_feature_dim))
            fused += image_feature_dim
        self.fuse = mlp(fused, max(d_model, fused // 2), d_model)

    def forward(self, obs: dict[str, Tensor], lead: int = 2) -> Tensor:
        """``obs[key]`` of shape ``(*lead_dims, *feature_shape)`` -> tokens ``(*lead_dims, d_model)``."""
        lead_shape = self.check(obs, lead)
        feats = []
        if self.state_mlp is not None:
            s = torch.cat([obs[k].reshape(-1, d).float() for k, d in self.state_dims.items()], dim=-1)
            feats.append(self.state_mlp(s))
        for (key, shape), net, proj in zip(self.image_shapes.items(), self.backbones, self.image_proj,
                                           strict=True):
            img = obs[key].reshape(-1, *shape).float()
            if self.channels_last:
                img = img.contiguous(memory_format=torch.channels_last)
            feats.append(proj(encode_distinct_frames(net, img, self.dedup_frames)))
        return self.fuse(torch.cat(feats, dim=-1)).reshape(*lead_shape, -1)
