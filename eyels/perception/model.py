"""The segmentation network: a compact U-Net for the five classes of docs/ARCHITECTURE.md, Frames, and a factory by name.

The net runs on a downscaled RGB frame (``input_size`` px square, e.g. 256 from 512) and returns
per-class logits at its input size; :mod:`eyels.perception.segmenter` upsamples them to the frame.
No pretrained weights are used or downloaded.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import torch
from torch import nn
from torch.nn import functional as F
from torch.nn.utils.fusion import fuse_conv_bn_eval

#: Segmentation classes (docs/ARCHITECTURE.md, Frames), index = label value.
CLASS_NAMES = ("background", "cannula", "cannula_shadow", "target", "target_shadow")
NUM_CLASSES = len(CLASS_NAMES)


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def ds_conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """Depthwise-separable 3×3 conv + BN + ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cin, 3, stride, 1, groups=cin, bias=False), nn.BatchNorm2d(cin), nn.ReLU(inplace=True),
        nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


_BLOCKS: dict[str, Callable[[int, int, int], nn.Module]] = {"conv": conv_bn_relu, "dsconv": ds_conv}


class UNet(nn.Module):
    """U-Net with ``len(channels)`` levels; level 0 works at ``input / unshuffle``.

    ``head="shuffle"`` adds a learned sub-cell residual (PixelShuffle) to the bilinear logits.
    The stem is a space-to-depth (``PixelUnshuffle``) of the input followed by a 3×3 conv, so the
    first level keeps every input pixel's value in its channels while running at a lower, cheaper
    resolution (narrow convs at high resolution are slow on CPUs). The level-0 logits are upsampled
    bilinearly to the input size. Input: (N, 3, S, S) float in [0, 1], S divisible by
    ``unshuffle · 2^(levels-1)``; output: (N, num_classes, S, S) logits.
    """

    def __init__(self, channels: Sequence[int] = (32, 48, 64, 96), num_classes: int = NUM_CLASSES,
                 block: str = "conv", unshuffle: int = 2, enc_convs: int = 2, dec_convs: int = 1,
                 head: str = "bilinear"):
        super().__init__()
        if block not in _BLOCKS:
            raise ValueError(f"model.block = {block!r}; allowed: {sorted(_BLOCKS)}")
        if unshuffle not in (1, 2, 4):
            raise ValueError(f"model.unshuffle = {unshuffle}; allowed: 1, 2 or 4")
        if len(channels) < 2 or any(int(c) <= 0 for c in channels):
            raise ValueError(f"model.channels = {list(channels)}; need ≥ 2 positive widths")
        if head not in ("bilinear", "shuffle"):
            raise ValueError(f"model.head = {head!r}; allowed: 'bilinear', 'shuffle'")
        if enc_convs < 1 or dec_convs < 1:
            raise ValueError(f"model.enc_convs = {enc_convs}, model.dec_convs = {dec_convs}; both must be ≥ 1")
        b = _BLOCKS[block]
        ch = [int(c) for c in channels]
        self.unshuffle = int(unshuffle)
        self.levels = len(ch)
        self.stem = nn.Sequential(nn.PixelUnshuffle(unshuffle) if unshuffle > 1 else nn.Identity(),
                                  conv_bn_relu(3 * unshuffle * unshuffle, ch[0]),
                                  *[b(ch[0], ch[0], 1) for _ in range(enc_convs - 1)])
        self.down = nn.ModuleList(
            nn.Sequential(b(ch[i - 1], ch[i], 2), *[b(ch[i], ch[i], 1) for _ in range(enc_convs - 1)])
            for i in range(1, len(ch)))
        self.up = nn.ModuleList(
            nn.Sequential(b(ch[i] + ch[i - 1], ch[i - 1], 1), *[b(ch[i - 1], ch[i - 1], 1) for _ in range(dec_convs - 1)])
            for i in range(len(ch) - 1, 0, -1))
        self.head = nn.Conv2d(ch[0], num_classes, 1)
        # "shuffle": a sub-cell residual — a 1×1 conv predicts unshuffle² logits per level-0 cell,
        # PixelShuffle puts them at input resolution, added to the bilinear coarse logits
        self.fine = None
        if head == "shuffle" and unshuffle > 1:
            self.fine = nn.Sequential(nn.Conv2d(ch[0], num_classes * unshuffle * unshuffle, 1),
                                      nn.PixelShuffle(unshuffle))

    @property
    def size_multiple(self) -> int:
        """Input sides must be a multiple of this."""
        return self.unshuffle * 2 ** (self.levels - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        feats = [self.stem(x - 0.5)]
        for d in self.down:
            feats.append(d(feats[-1]))
        y = feats[-1]
        for u, skip in zip(self.up, reversed(feats[:-1])):
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = u(torch.cat([y, skip], 1))
        out = self.head(y)
        if self.unshuffle > 1:
            out = F.interpolate(out, size=size, mode="bilinear", align_corners=False)
            if self.fine is not None:
                out = out + self.fine(y)
        return out


MODELS: dict[str, Callable[..., nn.Module]] = {"unet": UNet}


def build_model(name: str = "unet", **kwargs) -> nn.Module:
    """Build a segmentation net by registry name (``MODELS``) with its keyword arguments."""
    if name not in MODELS:
        raise ValueError(f"model.name = {name!r}; allowed: {sorted(MODELS)}")
    return MODELS[name](**kwargs)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def fuse_conv_bn(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` with every Conv2d followed by a BatchNorm2d (in a Sequential) folded into
    one Conv2d: the same function up to float rounding (~1e-5 on the logits), 3–25 % faster on the AMD EPYC
    in eager torch, depending on its load (ONNX Runtime folds them itself). For inference only: the copy has no BatchNorm to train."""
    return _fused(copy.deepcopy(model).eval())


def _fused(m: nn.Module) -> nn.Module:
    if isinstance(m, nn.Sequential):
        mods, out, i = list(m), [], 0
        while i < len(mods):
            if isinstance(mods[i], nn.Conv2d) and i + 1 < len(mods) and isinstance(mods[i + 1], nn.BatchNorm2d):
                out.append(fuse_conv_bn_eval(mods[i], mods[i + 1]))
                i += 2
            else:
                out.append(_fused(mods[i]))
                i += 1
        return nn.Sequential(*out)
    for name, child in list(m.named_children()):
        setattr(m, name, _fused(child))
    return m
