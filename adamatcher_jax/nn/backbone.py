"""ResNet-FPN backbone giving 1/8 and 1/2 feature maps (spec section 4; LoFTR's ResNetFPN_8_2).

Layout NHWC. Eval-mode BatchNorm uses running statistics; `model.train()` switches to batch
statistics (training issue).
"""

from __future__ import annotations

import jax
from flax import nnx

from .layers import batch_norm, conv, resize_bilinear_align_corners


class BasicBlock(nnx.Module):
    def __init__(self, cin: int, cout: int, stride: int, *, rngs: nnx.Rngs):
        self.conv1 = conv(cin, cout, 3, stride, rngs=rngs)
        self.bn1 = batch_norm(cout, rngs=rngs)
        self.conv2 = conv(cout, cout, 3, 1, rngs=rngs)
        self.bn2 = batch_norm(cout, rngs=rngs)
        if stride == 1:
            self.downsample_0 = None
            self.downsample_1 = None
        else:
            self.downsample_0 = conv(cin, cout, 1, stride, rngs=rngs)
            self.downsample_1 = batch_norm(cout, rngs=rngs)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.downsample_0 is not None:
            x = self.downsample_1(self.downsample_0(x))
        return jax.nn.relu(x + y)


class ResNetFPN(nnx.Module):
    """Returns (F8 [N, H/8, W/8, C3], F2 [N, H/2, W/2, C1]) for RGB input [N, H, W, 3]."""

    def __init__(self, initial_dim: int, block_dims, *, rngs: nnx.Rngs):
        c1, c2, c3 = block_dims
        self.conv1 = conv(3, initial_dim, 7, 2, rngs=rngs)
        self.bn1 = batch_norm(initial_dim, rngs=rngs)
        self.layer1 = nnx.List([BasicBlock(initial_dim, c1, 1, rngs=rngs), BasicBlock(c1, c1, 1, rngs=rngs)])
        self.layer2 = nnx.List([BasicBlock(c1, c2, 2, rngs=rngs), BasicBlock(c2, c2, 1, rngs=rngs)])
        self.layer3 = nnx.List([BasicBlock(c2, c3, 2, rngs=rngs), BasicBlock(c3, c3, 1, rngs=rngs)])
        self.layer3_outconv = conv(c3, c3, 1, rngs=rngs)
        self.layer2_outconv = conv(c2, c3, 1, rngs=rngs)
        self.layer2_outconv2_0 = conv(c3, c3, 3, rngs=rngs)
        self.layer2_outconv2_1 = batch_norm(c3, rngs=rngs)
        self.layer2_outconv2_3 = conv(c3, c2, 3, rngs=rngs)
        self.layer1_outconv = conv(c1, c2, 1, rngs=rngs)
        self.layer1_outconv2_0 = conv(c2, c2, 3, rngs=rngs)
        self.layer1_outconv2_1 = batch_norm(c2, rngs=rngs)
        self.layer1_outconv2_3 = conv(c2, c1, 3, rngs=rngs)

    def __call__(self, x):
        x0 = jax.nn.relu(self.bn1(self.conv1(x)))
        x1 = x0
        for blk in self.layer1:
            x1 = blk(x1)
        x2 = x1
        for blk in self.layer2:
            x2 = blk(x2)
        x3 = x2
        for blk in self.layer3:
            x3 = blk(x3)

        f8 = self.layer3_outconv(x3)
        t = self.layer2_outconv(x2) + _up2(f8)
        t = self.layer2_outconv2_0(t)
        f4 = self.layer2_outconv2_3(jax.nn.leaky_relu(self.layer2_outconv2_1(t), 0.01))
        t = self.layer1_outconv(x1) + _up2(f4)
        t = self.layer1_outconv2_0(t)
        f2 = self.layer1_outconv2_3(jax.nn.leaky_relu(self.layer1_outconv2_1(t), 0.01))
        return f8, f2


def _up2(x):
    return resize_bilinear_align_corners(x, 2 * x.shape[-3], 2 * x.shape[-2])
