"""The exported encoder's first two convolutions, re-arranged so that ONNX Runtime's CPU kernels run them faster.

The VAE's stem is conv1 (1 -> 8 channels, k4 s2) and conv2 (8 -> 16, k4 s2). ONNX Runtime computes convolutions
in blocks of 16 channels (NCHWc on AVX-512): an 8-channel conv1 output is padded to a block, reordered back to
plain NCHW (a pass over 127 x 127 x 16 floats) and fed to a slower kernel for inputs of fewer than 16 channels.

The same arithmetic in another layout avoids both. Write conv1's output rows and columns as 2a + dy and 2b + dx
(dy, dx in {0, 1}) and keep the four phases as channels (space-to-depth):
- conv1' computes that layout directly: a conv of stride 2 s1 and kernel k1 + s1 whose 4 x 8 = 32 output
  channels are conv1's filters shifted by (s1 dy, s1 dx);
- conv2 (stride 2, kernel k2) over conv1's output equals a stride-1 conv of kernel k2 / 2 over the 32 phases,
  its weights conv2's taps regrouped by phase.
Both are exact rewrites of the sums (only their order differs, a few float ulps; export's parity check covers
it). conv1' does 2.25x conv1's multiplies, on a layer that is the cheapest of the six; the reorder and the
slow kernel go: the fused tick takes 0.89x the time (paired ticks of the two step.onnx, same process).
"""

from __future__ import annotations

import torch
from torch import nn

# Activations that act on each value alone, so they commute with the re-arrangement.
_ELEMENTWISE = (nn.ReLU, nn.LeakyReLU, nn.ELU, nn.GELU, nn.SiLU, nn.Tanh, nn.Sigmoid, nn.Identity)


def _plain(conv: nn.Module) -> bool:
    """A square, unpadded, undilated, ungrouped Conv2d: the case the rewrite is written for."""
    return (isinstance(conv, nn.Conv2d) and conv.bias is not None and conv.groups == 1
            and conv.padding == (0, 0) and conv.dilation == (1, 1)
            and conv.kernel_size[0] == conv.kernel_size[1] and conv.stride[0] == conv.stride[1])


def space_to_depth_stem(layers: nn.Sequential, input_scale: float = 1.0) -> nn.Sequential | None:
    """layers = (conv1, elementwise activation, conv2, ...) -> the equivalent Sequential with the stem rewritten.

    input_scale multiplies conv1's weights (export folds the /255 of the uint8 depth into them). None when
    the stem is not of the form the rewrite holds for (conv2 of stride 2 and an even kernel, both plain).
    The caller checks the result against the original on a probe image (`stem_matches`).
    """
    if len(layers) < 3 or not (_plain(layers[0]) and _plain(layers[2])) or not isinstance(layers[1], _ELEMENTWISE):
        return None
    c1, act, c2 = layers[0], layers[1], layers[2]
    k1, s1 = c1.kernel_size[0], c1.stride[0]
    k2, s2 = c2.kernel_size[0], c2.stride[0]
    if s2 != 2 or k2 % 2 or c2.in_channels != c1.out_channels:
        return None
    n_in, n_mid, n_out = c1.in_channels, c1.out_channels, c2.out_channels
    conv1 = nn.Conv2d(n_in, 4 * n_mid, k1 + s1, stride=2 * s1)
    conv2 = nn.Conv2d(4 * n_mid, n_out, k2 // 2, stride=1)
    with torch.no_grad():
        conv1.weight.zero_()
        # Phase channel of (c, dy, dx) is c * 4 + dy * 2 + dx.
        w1 = conv1.weight.view(n_mid, 4, n_in, k1 + s1, k1 + s1)
        w2 = conv2.weight.view(n_out, n_mid, 4, k2 // 2, k2 // 2)
        for dy in (0, 1):
            for dx in (0, 1):
                phase = dy * 2 + dx
                w1[:, phase, :, s1 * dy:s1 * dy + k1, s1 * dx:s1 * dx + k1] = c1.weight * input_scale
                w2[:, :, phase] = c2.weight[:, :, dy::2, dx::2]
        conv1.bias.copy_(c1.bias.repeat_interleave(4))
        conv2.bias.copy_(c2.bias)
    return nn.Sequential(conv1, act, conv2, *list(layers)[3:])


def stem_matches(original: nn.Sequential, rewritten: nn.Sequential, probe: torch.Tensor, input_scale: float) -> bool:
    """True when rewritten(probe) equals original(probe * input_scale) in shape and to float32 rounding."""
    with torch.no_grad():
        want = original(probe * input_scale)
        got = rewritten(probe)
    if got.shape != want.shape:
        return False
    return bool((got - want).abs().max() <= 1e-5 * (1.0 + want.abs().max()))
