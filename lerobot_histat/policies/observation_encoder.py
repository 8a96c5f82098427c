"""One observation token per time step from proprio/environment state and (optionally) cameras.

- State: ``observation.state`` and, when present, ``observation.environment_state`` (already normalised
  by the pre-processor) are concatenated and embedded by an MLP.
- Cameras: each ``observation.images.<cam>`` goes through its own ResNet-18 (torchvision, trained from
  scratch by default: ``weights=None``; ``pretrained_weights`` = a LOCAL state_dict file, never a
  download). The first convolution takes the camera's channel count, so a depth camera (1 channel) or
  an RGB-D image (4 channels) works as well as RGB. Global-average-pooled features are projected to
  ``image_feature_dim``.
- Fusion: the state embedding and all camera features are concatenated and an MLP maps them to one
  ``d_model`` token (HiST-AT/LipVQ-VAE style "encode each modality, MLP into the shared space").
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn

from lerobot_histat.policies.observation_checks import ObservationMismatchError, check_observation

logger = logging.getLogger(__name__)

__all__ = ["ObservationEncoder", "ObservationShapeError", "resnet18_trunk"]


ObservationShapeError = ObservationMismatchError  # the name this module used to raise; kept for imports


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=max(1, channels // 16), num_channels=channels)


def resnet18_trunk(in_channels: int, group_norm: bool = True, weights_path: str | None = None) -> nn.Module:
    """ResNet-18 without its classifier: ``(B, C, H, W) -> (B, 512)``.

    ``weights_path``: optional local ``state_dict`` (``.safetensors`` or a ``torch.save`` file). Keys that do
    not fit (the first conv when ``in_channels != 3``, BatchNorm running stats under GroupNorm, ``fc.*``)
    are skipped with a log line.
    """
    net = torchvision.models.resnet18(weights=None, norm_layer=_group_norm if group_norm else None)
    if in_channels != 3:
        net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
    net.fc = nn.Identity()
    if weights_path:
        path = Path(weights_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"pretrained_backbone_weights={weights_path!r} is not a file; pass a local ResNet-18 state_dict "
                "(weights are never downloaded) or leave it unset to train from scratch"
            )
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
        own = net.state_dict()
        fitting = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        skipped = sorted(set(state) - set(fitting))
        net.load_state_dict(fitting, strict=False)
        logger.info("loaded %d backbone tensors from %s (skipped %d: %s)", len(fitting), path, len(skipped),
                    skipped[:5])
        if not fitting:
            raise ValueError(f"{path} holds no tensor matching a ResNet-18; is it a ResNet-18 state_dict?")
    return net


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class ObservationEncoder(nn.Module):
    """Maps a dict of per-step observation tensors ``(..., *shape)`` to tokens ``(..., d_model)``.

    Args:
        state_keys: state-like keys to concatenate (e.g. ``["observation.state",
            "observation.environment_state"]``) with their sizes.
        image_shapes: camera key -> expected ``(C, H, W)``.
    """

    def __init__(self, state_dims: dict[str, int], image_shapes: dict[str, tuple[int, int, int]], d_model: int,
                 state_hidden_dim: int = 256, image_feature_dim: int = 128, group_norm: bool = True,
                 pretrained_weights: str | None = None):
        super().__init__()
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
            self.backbones.append(resnet18_trunk(shape[0], group_norm, pretrained_weights))
            self.image_proj.append(nn.Linear(512, image_feature_dim))
            fused += image_feature_dim
        self.fuse = mlp(fused, max(d_model, fused // 2), d_model)

    @property
    def keys(self) -> list[str]:
        return list(self.state_dims) + list(self.image_shapes)

    def check(self, obs: dict[str, Tensor], lead: int) -> tuple[int, ...]:
        """Validate shapes (:func:`~lerobot_histat.policies.observation_checks.check_observation`); returns the
        leading (batch/time) shape. ``lead`` = number of leading dims."""
        return check_observation({**{k: (d,) for k, d in self.state_dims.items()}, **self.image_shapes}, obs,
                                 lead=lead)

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
            feats.append(proj(net(img)))
        return self.fuse(torch.cat(feats, dim=-1)).reshape(*lead_shape, -1)
