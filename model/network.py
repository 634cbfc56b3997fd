"""The correspondence network (paper section 5 and its supplement).

Two encoders: the 64^3 scan SDF crop to a 64 x 4^3 feature volume and the 32^3 CAD distance
field to 8 x 4^3, built from Conv-BatchNorm-ReLU blocks, residual blocks and "big blocks"
of two residual blocks. Their concatenation is reduced to a 40 x 4^3 bottleneck, from which
come the compatibility logit and the 3 scale values (cheap: no decoder needed) and the
decoder that upsamples to the 32^3 heatmap logits S over the CAD grid.

Inputs are normalised here, so callers pass raw values: scan SDF in metres (truncated at
0.15 m), CAD distance in voxel units.
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

SCAN_TRUNCATION = 0.15
CAD_DF_CLIP = 4.0  # voxels: beyond this the distance says little and only scales the input


@dataclass(frozen=True)
class NetworkConfig:
    name: str
    scan_channels: tuple[int, int, int, int]   # at 32^3, 16^3, 8^3, 4^3
    cad_channels: tuple[int, int, int]         # at 16^3, 8^3, 4^3
    bottleneck: int
    decoder_channels: tuple[int, int, int]     # at 8^3, 16^3, 32^3
    scan_res_blocks: tuple[int, int, int, int] = (2, 2, 1, 1)  # residual blocks at each scan level
    decoder_res_blocks: tuple[int, int, int] = (1, 1, 1)
    # Feed the CAD encoder's 8^3 and 16^3 features and the CAD field itself into the decoder at
    # the same resolutions, so the heatmap need not rebuild the CAD surface from a 4^3 code.
    cad_skips: bool = False

    def as_dict(self) -> dict:
        return asdict(self)


CONFIGS = {
    # As published: 64 x 4^3 scan features, 8 x 4^3 CAD features, a 40 x 4^3 bottleneck.
    "paper": NetworkConfig("paper", (32, 64, 64, 64), (16, 32, 8), 40, (64, 32, 16), (2, 2, 1, 1), (1, 1, 1)),
    # A quarter of the multiply-adds, for training on a 2-core CPU in a session.
    # (No residual blocks at full resolution, where most of the paper network's cost is.)
    "small": NetworkConfig("small", (8, 16, 32, 64), (8, 16, 8), 40, (32, 16, 8), (0, 2, 1, 1), (1, 1, 0), True),
}


def conv_block(cin: int, cout: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm3d(cout),
                         nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv3d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm3d(channels),
                                  nn.ReLU(inplace=True), nn.Conv3d(channels, channels, 3, 1, 1, bias=False),
                                  nn.BatchNorm3d(channels))

    def forward(self, x):
        return F.relu(x + self.body(x))


class ScanEncoder(nn.Module):
    """64^3 SDF crop -> C x 4^3: a strided convolution per level (32^3, 16^3, 8^3, 4^3), each
    followed by its residual blocks (two of them make the paper's "big block")."""

    def __init__(self, c: tuple[int, int, int, int], blocks: tuple[int, int, int, int]):
        super().__init__()
        layers, prev = [], 1
        for level, (ch, n) in enumerate(zip(c, blocks)):
            layers.append(conv_block(prev, ch, 2, 5 if level == 0 else 3))
            layers += [ResBlock(ch) for _ in range(n)]
            prev = ch
        self.layers = nn.Sequential(*layers)

    def forward(self, sdf):
        return self.layers(torch.clamp(sdf, -SCAN_TRUNCATION, SCAN_TRUNCATION) / SCAN_TRUNCATION)


class CadEncoder(nn.Module):
    """32^3 DF -> C x 4^3 in three blocks; ``--freeze-pretrained N`` fixes the first N after pre-training."""

    def __init__(self, c: tuple[int, int, int]):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(conv_block(1, c[0], 2), ResBlock(c[0])),   # 16^3
            nn.Sequential(conv_block(c[0], c[1], 2), ResBlock(c[1])),  # 8^3
            conv_block(c[1], c[2], 2))                               # 4^3

    def forward(self, df):
        return self.levels(df)[-1]

    def levels(self, df) -> list[torch.Tensor]:
        """[normalised field 32^3, features 16^3, 8^3, 4^3]."""
        x = torch.clamp(df, 0, CAD_DF_CLIP) / CAD_DF_CLIP
        out = [x]
        for layer in self.layers:
            x = layer(x)
            out.append(x)
        return out


class CadDecoder(nn.Module):
    """The auto-encoder half used to pre-train the CAD encoder (4^3 back to a 32^3 DF)."""

    def __init__(self, cin: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.ConvTranspose3d(cin, 16, 4, 2, 1), nn.ReLU(inplace=True),
            nn.ConvTranspose3d(16, 8, 4, 2, 1), nn.ReLU(inplace=True),
            nn.ConvTranspose3d(8, 1, 4, 2, 1))

    def forward(self, z):
        return self.layers(z)


class HeatmapDecoder(nn.Module):
    """Bottleneck B x 4^3 -> heatmap logits 32^3."""

    def __init__(self, cin: int, c: tuple[int, int, int], blocks: tuple[int, int, int],
                 skip_channels: tuple[int, int, int] = (0, 0, 0)):
        super().__init__()
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        prev = cin
        for ch, n, skip in zip(c, blocks, skip_channels):
            self.up.append(nn.Sequential(nn.ConvTranspose3d(prev, ch, 4, 2, 1, bias=False), nn.BatchNorm3d(ch),
                                         nn.ReLU(inplace=True)))
            merge = [conv_block(ch + skip, ch, 1, 1)] if skip else []
            self.merge.append(nn.Sequential(*merge, *[ResBlock(ch) for _ in range(n)]))
            prev = ch
        self.out = nn.Conv3d(prev, 1, 3, 1, 1)

    def forward(self, z, skips: list[torch.Tensor] | None = None):
        """``skips``: the CAD features at 8^3, 16^3 and 32^3 (when the network was built with them)."""
        for i, (up, merge) in enumerate(zip(self.up, self.merge)):
            z = up(z)
            if skips is not None:
                z = torch.cat([z, skips[i]], dim=1)
            z = merge(z)
        return self.out(z)[:, 0]


class CorrespondenceNet(nn.Module):
    def __init__(self, config: NetworkConfig = CONFIGS["small"]):
        super().__init__()
        self.config = config
        self.scan_encoder = ScanEncoder(config.scan_channels, config.scan_res_blocks)
        self.cad_encoder = CadEncoder(config.cad_channels)
        feat = config.scan_channels[3] + config.cad_channels[2]
        self.bottleneck = nn.Sequential(conv_block(feat, config.bottleneck, 1, 1), ResBlock(config.bottleneck))
        flat = config.bottleneck * 4 ** 3
        self.compatibility = nn.Sequential(nn.Flatten(), nn.Linear(flat, 128), nn.ReLU(inplace=True), nn.Linear(128, 1))
        self.scale = nn.Sequential(nn.Flatten(), nn.Linear(flat, 128), nn.ReLU(inplace=True), nn.Linear(128, 3))
        skips = (config.cad_channels[1], config.cad_channels[0], 1) if config.cad_skips else (0, 0, 0)
        self.decoder = HeatmapDecoder(config.bottleneck, config.decoder_channels, config.decoder_res_blocks, skips)

    # The stages apart, so inference can encode each crop and each CAD once and decode only kept pairs.
    def encode_scan(self, sdf):
        return self.scan_encoder(sdf[:, None] if sdf.dim() == 4 else sdf)

    def encode_cad(self, df):
        return self.cad_encoder(df[:, None] if df.dim() == 4 else df)

    def encode_cad_levels(self, df) -> list[torch.Tensor]:
        """The CAD encoder's outputs at 32^3 (the field), 16^3, 8^3 and 4^3."""
        return self.cad_encoder.levels(df[:, None] if df.dim() == 4 else df)

    def decode(self, z, cad_levels: list[torch.Tensor] | None = None):
        """Heatmap logits from the bottleneck (and the CAD levels, for a network with skips)."""
        if not self.config.cad_skips:
            return self.decoder(z)
        return self.decoder(z, [cad_levels[2], cad_levels[1], cad_levels[0]])

    def join(self, scan_feat, cad_feat):
        return self.bottleneck(torch.cat([scan_feat, cad_feat], dim=1))

    def heads(self, z):
        # Scales are predicted as a factor around 1 (the paper does not force positivity either).
        return self.compatibility(z)[:, 0], 1.0 + self.scale(z)

    def forward(self, scan_sdf, cad_df, decode: torch.Tensor | None = None):
        """``decode``: a boolean mask of the samples whose heatmaps are wanted (training needs
        only the positives'; the decoder is most of the cost). ``heatmap_logits`` then holds
        those rows only, and ``decoded`` the mask."""
        levels = self.encode_cad_levels(cad_df)
        z = self.join(self.encode_scan(scan_sdf), levels[-1])
        compat, scale = self.heads(z)
        out = {"compat_logit": compat, "scale": scale}
        if decode is not None:
            if not decode.any():
                out["heatmap_logits"], out["decoded"] = z.new_zeros((0,) + (cad_df.shape[-1],) * 3), decode
                return out
            levels = [x[decode] for x in levels]
            z = z[decode]
            out["decoded"] = decode
        out["heatmap_logits"] = self.decode(z, levels)
        return out


def _fold_batch_norms(module: nn.Module) -> None:
    """Fold each batch norm that follows a convolution in a Sequential into that convolution
    (eval-mode statistics), leaving an identity in its place."""
    for child in module.children():
        if isinstance(child, nn.Sequential):
            for i in range(len(child) - 1):
                conv, norm = child[i], child[i + 1]
                if not (isinstance(conv, (nn.Conv3d, nn.ConvTranspose3d)) and isinstance(norm, nn.BatchNorm3d)):
                    continue
                factor = norm.weight / torch.sqrt(norm.running_var + norm.eps)
                # A convolution's weight is (out, in, k...), a transposed one's (in, out, k...).
                shape = [1] * conv.weight.dim()
                shape[0 if isinstance(conv, nn.Conv3d) else 1] = -1
                bias = conv.bias if conv.bias is not None else torch.zeros_like(norm.running_mean)
                conv.weight = nn.Parameter(conv.weight * factor.view(shape))
                conv.bias = nn.Parameter((bias - norm.running_mean) * factor + norm.bias)
                child[i + 1] = nn.Identity()
        _fold_batch_norms(child)


@torch.no_grad()
def inference_copy(net: CorrespondenceNet) -> CorrespondenceNet:
    """An eval-mode copy of ``net`` that computes the same outputs faster on a CPU: batch norms
    folded into their convolutions, weights in the channels-last 3D layout (oneDNN's fast
    path: the decoder's 32^3 layers run about twice as fast as in the default layout)."""
    fast = copy.deepcopy(net).eval()
    _fold_batch_norms(fast)
    return fast.to(memory_format=torch.channels_last_3d)


def heatmap_from_logits(logits: torch.Tensor) -> torch.Tensor:
    """The final heatmap H = sigmoid(S) * softmax(S) over each sample's 32^3 grid."""
    flat = logits.flatten(1)
    return (torch.sigmoid(flat) * torch.softmax(flat, dim=1)).view_as(logits)


def multiply_adds(config: NetworkConfig) -> dict[str, float]:
    """Multiply-adds (G) of each part for one sample, counted from the layers' shapes."""
    net = CorrespondenceNet(config)
    counts = {}

    def count(module, shape, hooked=None):
        total = 0
        hooks = []
        hooked = hooked or module

        def hook(m, inp, out):
            nonlocal total
            if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d)):
                k = m.kernel_size[0] * m.kernel_size[1] * m.kernel_size[2]
                vox = out.shape[2] * out.shape[3] * out.shape[4] if isinstance(m, nn.Conv3d) else inp[0].shape[2] * inp[0].shape[3] * inp[0].shape[4]
                total += k * m.in_channels * m.out_channels * vox
        for m in hooked.modules():
            hooks.append(m.register_forward_hook(hook))
        with torch.no_grad():
            module(torch.zeros(shape))
        for h in hooks:
            h.remove()
        return total / 1e9

    net.eval()
    counts["scan_encoder"] = count(net.scan_encoder, (1, 1, 64, 64, 64))
    counts["cad_encoder"] = count(net.cad_encoder, (1, 1, 32, 32, 32))
    if config.cad_skips:
        with torch.no_grad():
            levels = net.encode_cad_levels(torch.zeros(1, 32, 32, 32))
        counts["decoder"] = count(lambda z: net.decode(z, levels), (1, config.bottleneck, 4, 4, 4), net.decoder)
    else:
        counts["decoder"] = count(net.decoder, (1, config.bottleneck, 4, 4, 4))
    return counts
