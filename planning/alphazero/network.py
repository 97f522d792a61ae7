"""The policy-value CNN ``f_θ(s) = (p, v)`` (paper §IV-E, DESIGN §5).

Layout (``C`` = ``channels``, ``H × W`` = the encoding's plane size, ``L`` altitude levels, ``N`` cells)::

    input [B, C_in, H, W]
      → stem: 3×3 conv–BN–ReLU (``covariance``: then ``downsample`` ERFNet downsamplers, each halving H and W)
      → encoder: ``blocks`` ERFNet non-bottleneck-1D residual blocks (dilations cycling 1, 2, 4), with a
        global-pooling-bias block after every ``pooling_every``-th one (KataGo; 0 = none)
      → policy head: pooling bias, three 3×3 conv–BN–SiLU blocks, then
           ``spatial``:    a 1×1 conv to L logits per cell → [B, L·N] (altitude-major, like the lattice)
           ``covariance``: global average + max pooling → linear → [B, A]
      → value head: pooling bias, three 3×3 conv–BN–SiLU blocks, global average + max pooling, linear,
        softplus → v = value_scale · softplus(z) > 0, able to approach 0; with ``value_per_budget`` times the
        remaining budget fraction b/B (read from the budget input plane).

Non-bottleneck-1D (Romera et al. 2017): ``y = ReLU(x + BN(conv1×3_d(ReLU(conv3×1_d(ReLU(BN(conv1×3(ReLU(
conv3×1(x)))))))))``: a 3×3 receptive field per pair of factorised convolutions at a third fewer weights.

Global pooling bias (Wu 2019, additive form): ``g = SiLU(BN(conv1×1(x)))`` with ``pooled_channels`` channels,
``x + Linear([mean_hw g, max_hw g])`` broadcast over the plane: every cell sees map-wide context.

The value head deliberately has no activation before the softplus (the authors' SiLU-then-softplus cannot go
below ≈ 1.4 in their units). Masking invalid actions happens outside the module (:func:`masked_log_softmax`),
so exported graphs stay mask-free.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812

from planning.alphazero.spec import Architecture, Encoding, NetworkConfig, Reward

__all__ = ["Architecture", "Encoding", "NetworkConfig", "PolicyValueNet", "Reward", "count_macs", "masked_log_softmax",
           "parameter_count"]


class NonBottleneck1D(nn.Module):
    """ERFNet's factorised residual block at one dilation."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        d = dilation
        self.conv3x1_1 = nn.Conv2d(channels, channels, (3, 1), padding=(1, 0))
        self.conv1x3_1 = nn.Conv2d(channels, channels, (1, 3), padding=(0, 1), bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv3x1_2 = nn.Conv2d(channels, channels, (3, 1), padding=(d, 0), dilation=(d, 1))
        self.conv1x3_2 = nn.Conv2d(channels, channels, (1, 3), padding=(0, d), dilation=(1, d), bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.conv3x1_1(x))
        y = F.relu(self.bn1(self.conv1x3_1(y)))
        y = F.relu(self.conv3x1_2(y))
        y = self.bn2(self.conv1x3_2(y))
        return F.relu(x + y)


class GlobalPoolingBias(nn.Module):
    """``x + Linear([mean g, max g])`` with ``g = SiLU(BN(conv1×1 x))``: map-wide context for every cell."""

    def __init__(self, channels: int, pooled_channels: int) -> None:
        super().__init__()
        self.pool_conv = nn.Conv2d(channels, pooled_channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(pooled_channels)
        self.bias = nn.Linear(2 * pooled_channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = F.silu(self.bn(self.pool_conv(x)))
        pooled = torch.cat([g.mean(dim=(2, 3)), g.amax(dim=(2, 3))], dim=1)
        return x + self.bias(pooled)[:, :, None, None]


class Downsampler(nn.Module):
    """ERFNet downsampler: ``BN(ReLU([conv3×3 stride 2 (C_out − C_in), maxpool 2×2 (C_in)]))``; H, W → ⌈·/2⌉."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        if out_channels <= in_channels:
            raise ValueError(f"network: a downsampler needs more output than input channels, got "
                             f"{in_channels} → {out_channels}")
        self.conv = nn.Conv2d(in_channels, out_channels - in_channels, 3, stride=2, padding=1)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = F.max_pool2d(x, 2, stride=2, ceil_mode=True)
        return F.relu(self.bn(torch.cat([self.conv(x), pooled], dim=1)))


def _conv_bn_silu(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.SiLU())


def _head_trunk(channels: int, config: Architecture) -> nn.Sequential:
    c, h = channels, config.head_channels
    layers: list[nn.Module] = [GlobalPoolingBias(c, config.pooled_channels)] if config.pooling_every else []
    layers += [_conv_bn_silu(c, h), _conv_bn_silu(h, h), _conv_bn_silu(h, h)]
    return nn.Sequential(*layers)


def _avg_max(x: torch.Tensor) -> torch.Tensor:
    """``[B, C, H, W] → [B, 2C]``: global average and max pooling."""
    return torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], dim=1)


class PolicyValueNet(nn.Module):
    """``forward(x [B, C_in, H, W]) → (logits [B, A], value [B])``; see the module docstring."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        arch = config.architecture
        c = arch.channels
        stem: list[nn.Module] = [nn.Conv2d(config.in_channels, c, 3, padding=1, bias=False),
                                 nn.BatchNorm2d(c), nn.ReLU()]
        for _ in range(arch.downsample):
            stem.append(Downsampler(c, 2 * c))
            c *= 2
        encoder: list[nn.Module] = []
        for i in range(arch.blocks):
            encoder.append(NonBottleneck1D(c, dilation=(1, 2, 4)[i % 3]))
            if arch.pooling_every and (i + 1) % arch.pooling_every == 0:
                encoder.append(GlobalPoolingBias(c, arch.pooled_channels))
        self.stem = nn.Sequential(*stem)
        self.encoder = nn.Sequential(*encoder)
        self.policy_trunk = _head_trunk(c, arch)
        self.value_trunk = _head_trunk(c, arch)
        h = arch.head_channels
        self.spatial = arch.encoding == "spatial"
        self.value_scale = arch.value_scale
        self.budget_channel = config.budget_channel if arch.value_per_budget else -1
        self.policy_out: nn.Module
        if self.spatial:
            self.policy_out = nn.Conv2d(h, config.levels, 1)
        else:
            self.policy_out = nn.Linear(2 * h, config.n_actions)
        self.value_out = nn.Linear(2 * h, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.encoder(self.stem(x))
        p = self.policy_trunk(z)
        if self.spatial:
            logits = self.policy_out(p).flatten(1)  # [B, L, H, W] → [B, L·N]: a = level·N + row·cols + col
        else:
            logits = self.policy_out(_avg_max(p))
        v = self.value_scale * F.softplus(self.value_out(_avg_max(self.value_trunk(z))).squeeze(1))
        if self.budget_channel >= 0:
            v = v * x[:, self.budget_channel, 0, 0]
        return logits, v


def masked_log_softmax(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``log p`` over the valid actions of each row; invalid entries get a large negative number (not −∞,
    so ``0 · log p`` stays 0 in the loss). ``logits [B, A]``, ``valid [B, A]`` bool."""
    masked = logits.masked_fill(~valid, -1e9)
    return torch.log_softmax(masked, dim=1)


def count_macs(model: nn.Module, example: torch.Tensor) -> int:
    """Multiply-accumulates of one forward pass of ``example`` (convolutions and linear layers)."""
    total = 0

    def conv_hook(module: nn.Conv2d, _inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        nonlocal total
        kh, kw = module.kernel_size
        total += output.numel() // output.shape[0] * (module.in_channels // module.groups) * kh * kw

    def linear_hook(module: nn.Linear, _inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        nonlocal total
        total += module.in_features * module.out_features

    handles = []
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            handles.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            handles.append(m.register_forward_hook(linear_hook))
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        model(example[:1])
    model.train(was_training)
    for h in handles:
        h.remove()
    return total


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
