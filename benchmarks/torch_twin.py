"""A PyTorch twin of the SGL network, for benchmarks only (torch is an optional dependency).

Same layers, widths, paddings, activations and width scaling as ``sgl_jax.model.SGLNet`` (conv
spatial block; the transformer variant is not twinned), run in channels_last (NHWC in memory),
so a PyTorch-vs-JAX timing compares the same arithmetic. ``tests/test_benchmarks.py`` checks
that the twin's parameter count equals the Flax model's for several configs, its outputs
equal the Flax model's, and its conv FLOPs on the 7-Scenes CPU preset's net match XLA's.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn

from sgl_jax.config import ModelConfig
from sgl_jax.model import (
    BRELU_MARGIN,
    CONF_CHANNELS,
    COORD_CHANNELS,
    context_kernel,
    scaled_channels,
)


class _BReLU1(torch.autograd.Function):
    """Clip to [0, 1 - 1e-6] with gradient ``leak`` outside the range (as ``model.brelu1``)."""

    @staticmethod
    def forward(ctx, x, leak):
        inside = (x >= 0.0) & (x <= 1.0 - BRELU_MARGIN)
        ctx.save_for_backward(inside)
        ctx.leak = leak
        return x.clamp(0.0, 1.0 - BRELU_MARGIN)

    @staticmethod
    def backward(ctx, grad):
        (inside,) = ctx.saved_tensors
        return grad * torch.where(inside, 1.0, ctx.leak), None


def _conv(cin: int, cout: int, kernel: int, stride: int = 1, relu: bool = True) -> nn.Module:
    layer = nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2)
    return nn.Sequential(layer, nn.ReLU(inplace=True)) if relu else layer


def _stem(width: float) -> tuple[nn.Sequential, int]:
    layers, cin = [], 3
    for features, stride in ((32, 1), (64, 2), (128, 2), (256, 2)):
        cout = scaled_channels(features, width)
        layers.append(_conv(cin, cout, 3, stride))
        cin = cout
    return nn.Sequential(*layers), cin


class TorchSGL(nn.Module):
    """``forward(x [B, 3, H, W] normalised, channels_last) -> (offsets [B, 3, h, w],
    conf [B, 64, h, w])``."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        if config.spatial_block != "conv":
            raise ValueError(
                f"the PyTorch twin covers spatial_block='conv' only, got {config.spatial_block!r}"
            )
        if config.head_width not in (None, config.width):
            raise ValueError(
                f"the PyTorch twin has one width; got head_width={config.head_width} "
                f"beside width={config.width}"
            )
        if config.pixel_points:
            raise ValueError("the PyTorch twin predicts one point per patch; got pixel_points=True")
        if config.feature_dropout:
            raise ValueError(
                f"the PyTorch twin has no dropout; got feature_dropout={config.feature_dropout}"
            )
        self.leak = config.brelu_leak
        c256, c512 = scaled_channels(256, config.width), scaled_channels(512, config.width)
        self.r1, r1_out = _stem(config.width)
        kernel = functools.partial(context_kernel, config)
        self.r2 = nn.Sequential(
            _conv(r1_out, c256, kernel(0)), _conv(c256, c256, 1), _conv(c256, c256, kernel(1))
        )
        self.r3 = nn.Sequential(
            _conv(c256, c512, kernel(2)),
            _conv(c512, c512, 1),
            _conv(c512, c512, kernel(3)),
            _conv(c512, c512, kernel(4), relu=False),
        )
        self.r3_shortcut = _conv(c256, c512, 1, relu=False)
        self.spatial = nn.Sequential(*[_conv(c512, c512, 1) for _ in range(config.spatial_layers)])
        self.confidence_block, s_out = _stem(config.width)
        c128 = scaled_channels(128, config.width)
        self.refinement = nn.Sequential(
            _conv(s_out, c128, 1, relu=False), _conv(c128, CONF_CHANNELS, 1, relu=False)
        )
        self.fusion = nn.Sequential(
            _conv(c512 + s_out, c512, 1),
            _conv(c512, c512, 1),
            _conv(c512, COORD_CHANNELS, kernel(5), relu=False),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r1 = self.r1(x)
        r2 = self.r2(r1) + r1
        r = self.spatial(self.r3(r2) + self.r3_shortcut(r2))
        s = self.confidence_block(x)
        conf = _BReLU1.apply(self.refinement(s), self.leak)
        offsets = self.fusion(torch.cat([r, s], dim=1))
        return offsets, conf


def build(config: ModelConfig) -> TorchSGL:
    """The twin for ``config`` in channels_last memory format (fp32, train mode)."""
    return TorchSGL(config).to(memory_format=torch.channels_last)


def load_flax_variables(net: TorchSGL, variables: dict) -> TorchSGL:
    """Copies the Flax weights of ``sgl_jax.model.SGLNet`` into ``net`` (in place).

    Both networks create their convolutions in the same order (receptive branch, shortcut,
    spatial block, confidence block, refinement, fusion), so the i-th ``_Conv_i`` of the Flax
    tree is the i-th ``nn.Conv2d`` of the twin. Kernels go from HWIO to OIHW.
    """
    flax_convs = sorted(variables["params"].items(), key=lambda item: int(item[0].split("_")[-1]))
    torch_convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    if len(flax_convs) != len(torch_convs):
        raise ValueError(f"{len(flax_convs)} Flax convs but {len(torch_convs)} in the twin")
    with torch.no_grad():
        for (_, layer), conv in zip(flax_convs, torch_convs, strict=True):
            (inner,) = layer.values()
            kernel = torch.from_numpy(np.asarray(inner["kernel"]).copy()).permute(3, 2, 0, 1)
            conv.weight.copy_(kernel)
            conv.bias.copy_(torch.from_numpy(np.asarray(inner["bias"]).copy()))
    return net


def param_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
