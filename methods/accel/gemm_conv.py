"""1-D convolutions as one time-major matrix product, for the ``"gemm"`` denoiser backend.

Why: at batch 1 PyTorch's CPU convolution (``slow_conv2d``: im2col, then ``weight @ columns``) multiplies a wide
weight by a matrix with only ``horizon`` columns. With MKL on the AMD EPYC machines this harness runs on, that
product moves the weight at about 2-3 GB/s, while the transposed product ``columns^T @ weight^T`` (the thin operand
on the left) is 3-5x faster on the same numbers (``bench/perf/conv_gemm.py`` measures both, layer by layer). So a
convolution here unfolds its input time-major, ``(batch * L_out, C_in * k)``, and multiplies it by the weight stored
once, pre-transposed, as ``(C_in * k, C_out)``. A transposed convolution is the adjoint: one product to
``(batch * L_in, C_out * k)``, then ``fold`` adds the overlapping taps (col2im).

For the harness's own ``TemporalUnet`` the backend goes further: the whole network runs time-major, as the frozen
``methods.accel.time_major.TimeMajorUnet`` (the speed layer's one time-major U-Net), every convolution one product
whose result is already the next layer's input (``time_major.TimeMajorConv``). Then every layer gains, the narrow
ones too, and no size rule is needed. Any other denoiser gets the channels-first rewrite below (``gemm_copy``),
layer by layer.

That rewrite costs a few extra small ops (pad, unfold, copy, transpose). At batch 1 it only pays for wide layers
with few rows (``batch * L_out``; ``batch * L_in`` for a transposed conv): a call uses it when the product reads
at least ``MIN_WEIGHT`` weight entries and has 2 to ``MAX_ROWS`` rows, or has one row and skips padding-only taps
of at least ``MIN_WEIGHT_ONE_ROW`` entries. At batch > 1 PyTorch runs the convolution through oneDNN instead,
whose fixed cost is higher, and the product pays for every layer up to ``MAX_ROWS_BATCHED`` rows. These are the
cases where the layer-by-layer measurements favour it; every other call runs the layer's own convolution. The
choice depends only on shapes, so it is the same on every run.

Either way the arithmetic is the same convolution summed in another order: outputs match ``nn.Conv1d`` to float
rounding (about 1e-6 relative), not bit for bit (tests/methods/accel/test_denoiser.py checks layers, networks and
plans).
"""
from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from methods.accel.time_major import static_shape as _static_shape

MIN_WEIGHT = 32768  # weight entries the product reads (taps that only see padding left out): 128 x 256 x 1 and up
MIN_WEIGHT_ONE_ROW = 65536  # one row is a matrix-vector product, which the native path does well too: the product
# only pays there when it skips padding-only taps of a wide layer (256 x 256 x 5 at length 1 reads 1 tap of 5)
MAX_ROWS = 8  # at batch 1, past 8 rows the layers measured run as fast natively (bench/perf/conv_gemm.py)
MAX_ROWS_BATCHED = 128  # batch > 1 runs natively through oneDNN, whose fixed cost is larger: the product wins
# for every layer measured up to 80 rows, and loses for the narrow ones from 160


def _use_gemm(weight_used: int, rows: int, skips_taps: bool, batch: int) -> bool:
    if batch > 1:
        return rows <= MAX_ROWS_BATCHED
    if rows == 1:
        return skips_taps and weight_used >= MIN_WEIGHT_ONE_ROW
    return weight_used >= MIN_WEIGHT and 2 <= rows <= MAX_ROWS


class GemmConv1d(nn.Module):
    """``nn.Conv1d`` (groups 1, dilation 1, zero padding) computed as ``unfold(x)^T @ W^T + b`` where that is
    faster (see the module docstring), else by the wrapped layer itself.

    Taps that only ever read the zero padding (a kernel of 5 on a sequence of 1 or 2) are left out of the product:
    they add exact zeros, and at the U-Net's deepest levels they would be most of the weight read."""

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        if conv.groups != 1 or conv.dilation != (1,) or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError(f"GemmConv1d supports groups=1, dilation=1, int zero padding; got {conv}")
        self.conv = conv
        self.k, self.stride, self.pad = conv.kernel_size[0], conv.stride[0], conv.padding[0]
        self.c_out = conv.out_channels
        w = conv.weight.detach()  # (C_out, C_in, k)
        self.register_buffer("weight_kc", w.permute(2, 1, 0).contiguous())  # (k, C_in, C_out): taps slice whole
        b = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(self.c_out, dtype=w.dtype, device=w.device)
        self.register_buffer("bias", b)

    def _taps(self, length: int) -> tuple[int, int, int]:
        """(first tap, number of taps, L_out): the taps j with some output l reading inside the sequence,
        0 <= l * stride + j - pad < length."""
        l_out = (length + 2 * self.pad - self.k) // self.stride + 1
        j0 = max(0, self.pad - (l_out - 1) * self.stride)
        j1 = min(self.k - 1, self.pad + length - 1)
        return j0, j1 - j0 + 1, l_out

    def uses_gemm(self, shape) -> bool:
        b, c_in, length = shape
        _, taps, l_out = self._taps(length)
        return self._picks(b, c_in, taps, l_out)

    def _picks(self, b: int, c_in: int, taps: int, l_out: int) -> bool:
        return _use_gemm(taps * c_in * self.c_out, b * l_out, taps < self.k, b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c_in, length = _static_shape(x)
        j0, taps, l_out = self._taps(length)
        if not self._picks(b, c_in, taps, l_out):
            return self.conv(x)
        w = self.weight_kc[j0:j0 + taps].reshape(taps * c_in, self.c_out)
        left = self.pad - j0
        right = (l_out - 1) * self.stride + taps - left - length
        if left or right:
            x = F.pad(x, (left, right))
        if taps == 1 and self.stride == 1:
            cols = x.transpose(1, 2).reshape(b * l_out, c_in)
        else:
            cols = x.unfold(2, taps, self.stride).permute(0, 2, 3, 1)  # (B, L_out, taps, C_in)
            cols = cols.reshape(b * l_out, taps * c_in)
        out = torch.addmm(self.bias, cols, w)  # (B * L_out, C_out)
        return out.view(b, l_out, self.c_out).transpose(1, 2)


class GemmConvTranspose1d(nn.Module):
    """``nn.ConvTranspose1d`` (groups 1, dilation 1, no output padding) as ``x^T @ W`` then col2im where that is
    faster, else by the wrapped layer itself."""

    def __init__(self, conv: nn.ConvTranspose1d):
        super().__init__()
        if conv.groups != 1 or conv.dilation != (1,) or conv.output_padding != (0,):
            raise ValueError(f"GemmConvTranspose1d supports groups=1, dilation=1, output_padding=0; got {conv}")
        self.conv = conv
        self.k, self.stride, self.pad = conv.kernel_size[0], conv.stride[0], conv.padding[0]
        self.c_out = conv.out_channels
        w = conv.weight.detach()  # (C_in, C_out, k)
        self.register_buffer("weight", w.reshape(w.shape[0], -1).contiguous())  # (C_in, C_out * k)
        b = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(self.c_out, dtype=w.dtype, device=w.device)
        self.register_buffer("bias", b)

    def uses_gemm(self, shape) -> bool:
        return _use_gemm(self.weight.numel(), shape[0] * shape[2], False, shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c_in, length = _static_shape(x)
        if not self.uses_gemm((b, c_in, length)):
            return self.conv(x)
        cols = torch.mm(x.transpose(1, 2).reshape(b * length, -1), self.weight)  # (B * L, C_out * k)
        cols = cols.view(b, length, -1).transpose(1, 2)  # (B, C_out * k, L): fold's column layout
        l_out = (length - 1) * self.stride - 2 * self.pad + self.k
        out = F.fold(cols, (1, l_out), (1, self.k), padding=(0, self.pad), stride=(1, self.stride))
        return out.view(b, self.c_out, l_out) + self.bias[:, None]


def gemm_rewrite(module: nn.Module) -> nn.Module:
    """What the ``gemm`` backend traces: the frozen ``TimeMajorUnet`` of a ``TemporalUnet``; for any other denoiser,
    ``gemm_copy`` (its convolutions wrapped, channels-first, under the size rule)."""
    from methods.accel.time_major import TimeMajorUnet
    from methods.backbone.unet import TemporalUnet  # (already loaded by time_major)

    if type(module) is TemporalUnet:
        try:
            return TimeMajorUnet(module, frozen=True)
        except ValueError:
            pass
    return gemm_copy(module)


def uses_gemm(layer: nn.Module, shape) -> bool:
    """Whether the wrapped ``layer`` runs an input of ``shape`` as the product (False for any other module)."""
    return isinstance(layer, (GemmConv1d, GemmConvTranspose1d)) and layer.uses_gemm(tuple(shape))


def gemm_copy(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` with every supported ``Conv1d`` / ``ConvTranspose1d`` wrapped (the original is
    untouched; layers the rewrite does not support stay as they are)."""
    out = copy.deepcopy(module)
    for child in list(out.modules()):
        if isinstance(child, (GemmConv1d, GemmConvTranspose1d)):
            continue
        for attr, layer in list(child.named_children()):
            try:
                if type(layer) is nn.Conv1d:
                    setattr(child, attr, GemmConv1d(layer))
                elif type(layer) is nn.ConvTranspose1d:
                    setattr(child, attr, GemmConvTranspose1d(layer))
            except ValueError:
                continue
    return out


__all__ = ["GemmConv1d", "GemmConvTranspose1d", "MAX_ROWS", "MAX_ROWS_BATCHED", "MIN_WEIGHT", "MIN_WEIGHT_ONE_ROW",
           "gemm_copy", "gemm_rewrite", "uses_gemm"]
