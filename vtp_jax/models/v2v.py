"""The V2V encoder-decoder of VoxelPose (CPN root net and the VoxelPose PRN baseline).

References: Moon et al. 2018 (V2V-PoseNet); VoxelPose ``v2v_net.py`` (PROTOCOLS.md 1.5):
k7 front conv (in->16) + Res(16->32); skip1 = Res(32); pool; Res(32->64); skip2 = Res(64);
pool; Res(64->128); Res(128) (mid); Res(128); deconv(128->64) + skip2; Res(64);
deconv(64->32) + skip1; 1x1x1 head (32->out) with no activation. Conv/deconv weights
N(0, 0.001), biases 0. About 3.33 M parameters for in = out = 17.
"""

import flax.linen as nn
import jax

from vtp_jax.models.layers import Conv3DBlock, Deconv3DBlock, MaxPool3D, Res3DBlock, conv3d


class V2VNet(nn.Module):
    """V2V network on channels-last volumes.

    Attributes:
      out_channels: output channels (1 for the CPN, J for the PRN).
      widths: (front, level0, level1, level2) channel widths; reference (16, 32, 64, 128).
      front_kernel: kernel size of the first conv (7 in the reference).
      bn_axis_name: forwarded to every ``MaskedBatchNorm`` (pool stats over a vmap axis).
      point_groups: forwarded to the 3x3x3 convs (``vtp_jax.ops.winograd.conv3x3``): in
        V2V nothing runs beside a conv, so a level with too few x-tiles for x-groups
        (the CPN's 20x20x5) splits its per-point products to use a second CPU core.
        1: off.
    """

    out_channels: int
    widths: tuple[int, int, int, int] = (16, 32, 64, 128)
    front_kernel: int = 7
    bn_axis_name: str | None = None
    point_groups: int = 16

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None, *,
                 train: bool) -> jax.Array:
        """Maps [B, X, Y, Z, C_in] -> [B, X, Y, Z, out_channels] (X, Y, Z divisible by 4).

        ``mask`` [B] bool restricts BatchNorm statistics to valid rows (see layers.py).
        """
        if x.ndim != 5 or any(n % 4 for n in x.shape[1:4]):
            raise ValueError(f"V2VNet (vtp_jax/models/v2v.py): input must be [B, X, Y, Z, C] "
                             f"with X, Y, Z divisible by 4 (two 2x poolings), got {x.shape}")
        w0, w1, w2, w3 = self.widths
        kw = dict(bn_axis_name=self.bn_axis_name, point_groups=self.point_groups)
        up = dict(bn_axis_name=self.bn_axis_name)  # the deconvs are einsums, not convs
        x = Conv3DBlock(w0, self.front_kernel, **kw)(x, mask, train=train)
        x = Res3DBlock(w1, **kw)(x, mask, train=train)
        skip1 = Res3DBlock(w1, **kw)(x, mask, train=train)
        x = MaxPool3D(2)(x)
        x = Res3DBlock(w2, **kw)(x, mask, train=train)
        skip2 = Res3DBlock(w2, **kw)(x, mask, train=train)
        x = MaxPool3D(2)(x)
        x = Res3DBlock(w3, **kw)(x, mask, train=train)
        x = Res3DBlock(w3, **kw)(x, mask, train=train)  # mid
        x = Res3DBlock(w3, **kw)(x, mask, train=train)
        x = Deconv3DBlock(w2, **up)(x, mask, train=train) + skip2
        x = Res3DBlock(w2, **kw)(x, mask, train=train)
        x = Deconv3DBlock(w1, **up)(x, mask, train=train) + skip1
        return conv3d(self.out_channels, 1, w1, init="v2v", name="head")(x)
