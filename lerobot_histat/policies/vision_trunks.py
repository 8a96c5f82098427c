"""Camera trunks, and encoding each distinct frame of a batch once.

Trunks (``--policy.vision_backbone``), each ``(N, C, H, W) -> (N, out_dim)`` with a ``feature_map`` part
``(N, C, H, W) -> (N, map_channels, h, w)`` that camera-cell tokens read:

- ``resnet18``: torchvision's ResNet-18 without its classifier, GroupNorm by default, trained from scratch
  (``weights_path``: a LOCAL state_dict, never a download), as the paper and LipVQ-VAE encode RGB-D.
- ``plain_conv``: the small CNN of ManiSkill's own RGB baselines (4 conv-ReLU-maxpool blocks of 16, 32, 64
  and 128 channels, then a 1x1 conv), about a tenth of ResNet-18's cost at 64x64 on a CPU
  (``benchmarks/camera_step.py``). Its map is pooled to 4x4 and flattened, so it keeps where things are.

The first convolution takes the camera's channel count: depth (1), RGB (3) or RGB-D (4).

:func:`encode_distinct_frames` runs a trunk once per distinct frame: a training batch of an in-context
policy repeats frames (query windows padded at an episode's start repeat its first frame; windows of one
episode overlap). It is exact: a trunk whose output for a frame does not depend on the other frames of the
batch (GroupNorm, or any trunk in eval mode) gives the same outputs, and autograd sums the gradient of a
repeated frame's copies as it would for separate copies.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn

logger = logging.getLogger(__name__)

__all__ = ["VISION_BACKBONES", "PlainConvTrunk", "encode_distinct_frames", "feature_map", "make_trunk",
           "resnet18_trunk", "trunk_out_dim"]

VISION_BACKBONES = ("resnet18", "plain_conv")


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
        _load_local_weights(net, weights_path)
    return net


def _load_local_weights(net: nn.Module, weights_path: str) -> None:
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
    logger.info("loaded %d backbone tensors from %s (skipped %d: %s)", len(fitting), path, len(skipped), skipped[:5])
    if not fitting:
        raise ValueError(f"{path} holds no tensor matching the trunk; is it a state_dict of this backbone?")


class PlainConvTrunk(nn.Module):
    """ManiSkill's RGB-baseline CNN: ``(B, C, H, W) -> (B, 128 * 4 * 4)`` (the map pooled to 4x4, flattened)."""

    def __init__(self, in_channels: int, pooled: int = 4):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for width in (16, 32, 64, 128):
            layers += [nn.Conv2d(c, width, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2, 2)]
            c = width
        layers += [nn.Conv2d(c, 128, 1), nn.ReLU(inplace=True)]
        self.cnn = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(pooled)
        self.out_dim = 128 * pooled * pooled
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.zeros_(m.bias)

    def forward(self, img: Tensor) -> Tensor:
        return self.pool(self.cnn(img)).flatten(1)


def make_trunk(name: str, in_channels: int, group_norm: bool = True, weights_path: str | None = None) -> nn.Module:
    """The trunk ``--policy.vision_backbone=name`` for a camera of ``in_channels`` channels."""
    if name == "resnet18":
        return resnet18_trunk(in_channels, group_norm, weights_path)
    if name == "plain_conv":
        net = PlainConvTrunk(in_channels)
        if weights_path:
            _load_local_weights(net, weights_path)
        return net
    raise ValueError(f"unknown vision_backbone {name!r}; choose one of {list(VISION_BACKBONES)}")


def trunk_out_dim(trunk: nn.Module) -> int:
    """Size of a trunk's pooled feature vector."""
    return int(getattr(trunk, "out_dim", 512))


def feature_map(trunk: nn.Module) -> tuple[nn.Module, int]:
    """The part of ``trunk`` that gives its spatial map, and the map's channels (camera-cell tokens)."""
    if isinstance(trunk, PlainConvTrunk):
        return trunk.cnn, 128
    if isinstance(trunk, torchvision.models.ResNet):
        return nn.Sequential(trunk.conv1, trunk.bn1, trunk.relu, trunk.maxpool, trunk.layer1, trunk.layer2,
                             trunk.layer3, trunk.layer4), 512
    raise TypeError(f"no feature map is known for a {type(trunk).__name__} trunk")


def _batch_dependent(net: nn.Module) -> bool:
    """True where a frame's output depends on the other frames of the batch (BatchNorm in training)."""
    return net.training and any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules())


def distinct_frames(images: Tensor) -> tuple[Tensor, Tensor]:
    """``images (N, ...)`` -> (indices of one copy of each distinct frame ``(U,)``, ``inverse (N,)``) with
    ``images[indices][inverse]`` equal to ``images``; exact (compares every value, not a hash)."""
    flat = images.reshape(images.shape[0], -1)
    _, inverse = torch.unique(flat, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), images.shape[0], dtype=torch.long, device=images.device)
    first.scatter_reduce_(0, inverse, torch.arange(images.shape[0], device=images.device), reduce="amin")
    return first, inverse


def encode_distinct_frames(net: nn.Module, images: Tensor, enabled: bool = True) -> Tensor:
    """``net(images)`` computed once per distinct frame of ``images (N, C, H, W)`` (see the module docstring).
    Falls back to the plain call where it would not be exact (BatchNorm in training) or nothing repeats."""
    if not enabled or images.shape[0] < 2 or _batch_dependent(net):
        return net(images)
    first, inverse = distinct_frames(images)
    if first.numel() == images.shape[0]:
        return net(images)
    return net(images[first])[inverse]
