"""Backbones and heads: PoseNet2, Hinted Embedding and Hinted Residual (their settings:
``trainer.config.ModelConfig``, re-exported here).

Every model maps an image to a 1024-d (GoogLeNet) or other embedding, then a
head maps (embedding[, hint]) to a whitened 5-vector: planar position (2),
altitude (1), heading as (cos, sin) (2). Images arrive as uint8 (B, H, W, 3)
and are normalized to [-1, 1] on the device.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor, nn

from trainer.config import BACKBONES, ModelConfig
from trainer.errors import BackboneUnavailableError, WeightsError
from trainer.nets.whitening import Whitening


class SmallCNN(nn.Module):
    """A small CNN for CPU runs and tests: four strided conv blocks, global pooling, 256-d."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        c = [3, width, 2 * width, 4 * width, 8 * width]
        layers: list[nn.Module] = []
        for i in range(4):
            layers += [
                nn.Conv2d(c[i], c[i + 1], 3, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(c[i + 1]),
                nn.ReLU(inplace=True),
            ]
        self.features = nn.Sequential(*layers)
        # 2 x 2 pooled grid, not a global mean: where things are in the frame says where the camera is
        self.pool = nn.AdaptiveAvgPool2d(2)
        self.out_dim = c[-1] * 4

    def forward(self, x: Tensor) -> Tensor:
        return torch.flatten(self.pool(self.features(x)), 1)


def _import_torchvision(name: str) -> ModuleType:
    """torchvision, imported only for its backbones: the small CNN trains without it (a CPU-only
    torch for which no matching torchvision build is at hand, as in a CPU trainer image)."""
    try:
        import torchvision
    except (ImportError, RuntimeError, OSError) as e:  # a build for another torch fails at import
        raise BackboneUnavailableError(
            f"--backbone {name} needs torchvision, which does not load here ({e}); install the "
            f"torchvision release built for torch {torch.__version__}, or use --backbone small"
        ) from e
    return torchvision


def _torchvision(name: str, pretrained: bool, weights_file: Path | None) -> tuple[nn.Module, int]:
    torchvision = _import_torchvision(name)
    if name == "googlenet":
        weights = torchvision.models.GoogLeNet_Weights.IMAGENET1K_V1 if pretrained else None
        # inputs are already in [-1, 1]: torchvision's own input transform must stay off
        if weights is None:
            net = torchvision.models.googlenet(
                weights=None, aux_logits=False, transform_input=False, init_weights=True
            )
        else:
            # torchvision loads ImageNet weights with the auxiliary heads; drop them afterwards
            net = _fetch(
                name, lambda: torchvision.models.googlenet(weights=weights, transform_input=False)
            )
            net.aux_logits = False  # type: ignore[assignment]
            net.aux1 = None  # type: ignore[assignment]
            net.aux2 = None  # type: ignore[assignment]
        dim = 1024
    else:
        builders = {
            "resnet18": (torchvision.models.resnet18, "ResNet18_Weights", 512),
            "resnet34": (torchvision.models.resnet34, "ResNet34_Weights", 512),
            "resnet50": (torchvision.models.resnet50, "ResNet50_Weights", 2048),
        }
        build, wname, dim = builders[name]
        weights = getattr(torchvision.models, wname).IMAGENET1K_V1 if pretrained else None
        net = _fetch(name, lambda: build(weights=weights))
    net.fc = nn.Identity()
    if weights_file is not None:
        try:
            state = torch.load(weights_file, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError) as e:
            raise WeightsError(
                f"{weights_file}: cannot load weights ({e}); give a state_dict file saved with torch.save"
            ) from e
        state = {k: v for k, v in state.items() if not k.startswith(("fc.", "aux"))}
        missing, _unexpected = net.load_state_dict(state, strict=False)
        if missing:
            raise WeightsError(f"{weights_file}: not {name} weights (missing {missing[:3]} ...)")
    return net, dim


def _fetch(name: str, build: Callable[[], nn.Module]) -> nn.Module:
    try:
        return build()
    except (OSError, RuntimeError) as e:  # URLError is an OSError
        raise WeightsError(
            f"could not fetch the ImageNet weights of {name} ({e}); download them where there is a "
            f"network (torchvision.models.{name}(weights='IMAGENET1K_V1')), save the state_dict and "
            "pass --weights FILE, or train without --pretrained"
        ) from e


def make_backbone(
    name: str, pretrained: bool = False, weights_file: Path | None = None
) -> tuple[nn.Module, int]:
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
    if name == "small":
        if pretrained or weights_file:
            raise WeightsError(
                "the small CNN has no pretrained weights; drop --pretrained/--weights"
            )
        net = SmallCNN()
        return net, net.out_dim
    return _torchvision(name, pretrained, weights_file)


def mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(dims[:-1]):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(dims[-2], dims[-1]))
    return nn.Sequential(*layers)


class PoseNet(nn.Module):
    """Backbone + head + whitening; ``forward`` returns whitened predictions (B, 5)."""

    def __init__(
        self, cfg: ModelConfig, whitening: Whitening | None = None, weights_file: Path | None = None
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone, self.emb_dim = make_backbone(cfg.backbone, cfg.pretrained, weights_file)
        self.whitening = whitening or Whitening(cfg.pose)
        if self.whitening.kind != cfg.pose:
            raise ValueError(
                f"a {cfg.pose} model with a whitening of {self.whitening.kind} poses: fit the "
                "whitening on the poses the model is to predict"
            )
        dim = self.whitening.dim  # 5 aerial (x, y, z, cos, sin), 7 for 6-DoF
        in_dim = self.emb_dim + (dim if cfg.hinted else 0)
        self.head = mlp([in_dim, *cfg.head_hidden(), dim])

    @staticmethod
    def normalize(images: Tensor) -> Tensor:
        """uint8 (B, H, W, 3) to float (B, 3, H, W) in [-1, 1], on the images' device."""
        x = images.permute(0, 3, 1, 2).float()
        return x.mul_(1.0 / 127.5).sub_(1.0)

    def embed(self, images: Tensor) -> Tensor:
        x = self.normalize(images)
        if x.is_cuda:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.backbone(x)  # (B, D)

    def predict(self, emb: Tensor, hint: Tensor | None = None) -> Tensor:
        """Whitened prediction from an embedding; the Hinted Residual adds the hint in whitened space."""
        if not self.cfg.hinted:
            return self._head(emb)
        if hint is None:
            raise ValueError(f"a {self.cfg.kind} model needs a hint")
        out = self._head(torch.cat([emb, hint.to(emb.dtype)], dim=1))
        return out + hint.float() if self.cfg.kind == "hinted_residual" else out

    def _head(self, z: Tensor) -> Tensor:
        """The head, its last layer and output in float32 even under a bfloat16 autocast: the
        output is a pose in whitened units, where bfloat16's 8 bits would round a value of 2 to
        steps of 1/64 (tens of metres in a region a few km across), and the Hinted Residual's
        sum with the hint would round the hint alike."""
        h = self.head[:-1](z)
        with torch.autocast(z.device.type, enabled=False):
            return self.head[-1](h.float())

    def forward(self, images: Tensor, hint: Tensor | None = None) -> Tensor:
        return self.predict(self.embed(images), hint)
