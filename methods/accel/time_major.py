"""The time-major ``TemporalUnet`` of the speed layer (``TimeMajorUnet``): the same parameters, the same function (to
float round-off), with activations kept as ``(batch, horizon, channels)``, the layout the U-Net's input and output
already have, so no activation is transposed and GroupNorm reads the same memory as a channels-last view. One walk
of the network (``forward``) with two ways to run its convolutions:

* trainable (``TimeMajorUnet(net)``; the training speed option ``unet_layout="time_major"``, ``enabled``): the
  network's own parameters on every call, so gradients reach them; the wide convolutions as one matrix product per
  output position (``conv``, below), the others native; Mish from one exponential (``mish``).
* frozen (``TimeMajorUnet(net, frozen=True)``; the ``gemm`` inference backend of ``methods.accel.denoiser``, built
  once per trace): every convolution one product of its input windows and a weight copied once, pre-transposed
  (``TimeMajorConv``: the product MKL does fast at batch 1, see ``methods.accel.gemm_conv``), the native Mish.

The two sum in different orders, so each keeps its own numerics (the trainable one is what a time-major training
run computed before; the frozen one what the ``gemm`` backend planned).

Training, in detail:

Why: at the paper's batch of 256, most of a CPU training step is the convolutions of the deep levels (256 channels
at length 4, 128 at length 8), and oneDNN runs them at a fraction of what the same core does on a plain matrix
product. In time-major memory the input window of one output position is a contiguous run of ``taps * channels``
numbers in each row, so ``out[:, m] = x[:, a:a+n].flatten(1) @ W[taps]`` is a strided matrix product with no copy
(no im2col), and the taps that would only read zero padding are never multiplied. Backward is two more products per
position (input and weight gradients), accumulated into slices. The narrow, long layers (32 and 64 channels) gain
nothing from that and stay with the native convolution, on the channels-last view of the same memory, which is also
what GroupNorm's channels-last kernel reads; so no layer copies the activations into another layout.

Which layers take the product is a fixed rule on shapes (``uses_product``), set from the layer timings of
``python -m bench.perf.time_major_layers``, so it is the same on every run. Enabled by the training speed option
``unet_layout="time_major"`` (``methods.accel.train``): only while the loss runs, only on the training module.
"""
from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import nn

from methods.backbone.unet import ConvBlock, ResidualTemporalBlock, TemporalUnet

__all__ = ["LAYOUTS", "TimeMajorConv", "TimeMajorUnet", "conv", "conv_plan", "conv_transpose_plan", "enabled",
           "forward", "mish", "native_conv", "uses_product"]

LAYOUTS = ("channels_first", "time_major")
# a convolution runs as per-position products when its input is at most this long and its weight has at least this
# many numbers (c_in * c_out * k); at the paper's batch of 256 the products win 1.3-2.3x there and lose or tie on
# the 32-channel layers and at lengths 16-32 (results/benchmarks/time_major_layers_cpu.json)
MAX_PRODUCT_LENGTH = 8
MIN_PRODUCT_WEIGHT = 16384


def uses_product(c_in: int, c_out: int, kernel: int, length: int) -> bool:
    return length <= MAX_PRODUCT_LENGTH and c_in * c_out * kernel >= MIN_PRODUCT_WEIGHT


@functools.lru_cache(maxsize=None)
def conv_plan(length: int, kernel: int, stride: int, padding: int) -> tuple[tuple[int, int, int], ...]:
    """Per output position of a ``Conv1d``: ``(first input position, taps, first tap)`` of the taps that read real
    input (the others only read zero padding)."""
    out_len = (length + 2 * padding - kernel) // stride + 1
    plan = []
    for m in range(out_len):
        start = m * stride - padding
        lo, hi = max(0, -start), min(kernel, length - start)
        plan.append((start + lo, hi - lo, lo))
    return tuple(plan)


@functools.lru_cache(maxsize=None)
def conv_transpose_plan(length: int, kernel: int, stride: int, padding: int) -> tuple[tuple[int, int, int], ...]:
    """Per output position of a ``ConvTranspose1d``, in the row blocks of ``transpose_weight``'s stack: output ``m``
    reads inputs ``l`` with tap ``m + padding - l * stride``; for consecutive ``l`` those taps step down by
    ``stride``, so each phase ``(m + padding) % stride`` gets its own stack of taps, ordered by ``l``."""
    out_len = (length - 1) * stride - 2 * padding + kernel
    offsets, total = [], 0
    for r in range(stride):
        offsets.append(total)
        total += len(range(r, kernel, stride))
    plan = []
    for m in range(out_len):
        r, l_max = (m + padding) % stride, (m + padding) // stride
        n_taps = len(range(r, kernel, stride))
        l_lo, l_hi = max(0, l_max - n_taps + 1), min(length - 1, l_max)
        # block q in phase r's stack holds tap r + (n_taps - 1 - q) * stride, i.e. input l = l_max - n_taps + 1 + q
        plan.append((l_lo, l_hi - l_lo + 1, offsets[r] + l_lo - (l_max - n_taps + 1)))
    return tuple(plan)


def conv_weight(weight: torch.Tensor) -> torch.Tensor:
    """``Conv1d`` weight ``(c_out, c_in, k)`` -> ``(k * c_in, c_out)``, row ``j * c_in + c``."""
    c_out, c_in, k = weight.shape
    return weight.permute(2, 1, 0).reshape(k * c_in, c_out)


def transpose_weight(weight: torch.Tensor, stride: int) -> torch.Tensor:
    """``ConvTranspose1d`` weight ``(c_in, c_out, k)`` -> the phase stacks of ``conv_transpose_plan``."""
    k = weight.shape[2]
    taps = [j for r in range(stride) for j in reversed(range(r, k, stride))]
    return weight[:, :, taps].permute(2, 0, 1).reshape(len(taps) * weight.shape[0], weight.shape[1])


class _BandedProduct(torch.autograd.Function):
    """``out[:, m] = x[:, a:a+n].flatten(1) @ w[t*c_in:(t+n)*c_in] + bias`` for each ``(a, n, t)`` of the plan."""

    @staticmethod
    def forward(ctx, x, w, bias, plan):
        b, length, c_in = x.shape
        c_out = w.shape[1]
        rows = x.reshape(b, length * c_in)
        if torch.compiler.is_compiling():  # dynamo cannot trace a strided out=; one small copy instead
            out = torch.cat([torch.addmm(bias, rows[:, a * c_in:(a + n) * c_in], w[t * c_in:(t + n) * c_in])
                             for a, n, t in plan], dim=1)
        else:
            out = x.new_empty(b, len(plan) * c_out)
            for m, (a, n, t) in enumerate(plan):
                torch.addmm(bias, rows[:, a * c_in:(a + n) * c_in], w[t * c_in:(t + n) * c_in],
                            out=out[:, m * c_out:(m + 1) * c_out])
        ctx.save_for_backward(x, w)
        ctx.plan = plan
        return out.view(b, len(plan), c_out)

    @staticmethod
    def backward(ctx, grad):
        x, w = ctx.saved_tensors
        b, length, c_in = x.shape
        c_out = w.shape[1]
        rows = x.reshape(b, length * c_in)
        g = grad.reshape(b, -1)
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gx = x.new_zeros(b, length * c_in) if need_x else None
        gw = torch.zeros_like(w) if need_w else None
        for m, (a, n, t) in enumerate(ctx.plan):
            gm = g[:, m * c_out:(m + 1) * c_out]
            if need_x:
                gx[:, a * c_in:(a + n) * c_in].addmm_(gm, w[t * c_in:(t + n) * c_in].t())
            if need_w:
                gw[t * c_in:(t + n) * c_in].addmm_(rows[:, a * c_in:(a + n) * c_in].t(), gm)
        gb = grad.sum((0, 1)) if need_b else None
        return (gx.view_as(x) if need_x else None), gw, gb, None


class _Mish(torch.autograd.Function):
    """``x * tanh(softplus(x))`` from one exponential: with ``n = e^x (e^x + 2)``, ``tanh(softplus(x)) = n / (n +
    2)``; the gradient is ``t + x (1 - t^2) sigmoid(x)``. The native kernel (tanh and log1p, each dearer than an
    exp) is 1.9-2.1x slower forward + backward on a 2-core AMD EPYC. ``x`` is clamped at 20 first: beyond it
    ``n / (n + 2)`` is 1 in float32 either way."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        e = x.clamp(max=20.0).exp_()
        n = (e + 2).mul_(e)
        return n.div_(n + 2).mul_(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        e = x.clamp(max=20.0).exp_()
        n = (e + 2).mul_(e)
        t = n.div_(n + 2)
        sigmoid = e.div_(e + 1)
        return (1 - t * t).mul_(sigmoid).mul_(x).add_(t).mul_(grad)


def mish(x: torch.Tensor) -> torch.Tensor:
    return _Mish.apply(x)


def _as_channels_last(h: torch.Tensor) -> torch.Tensor:
    """``(b, L, c)`` time-major -> the ``(b, c, 1, L)`` channels-last view of the same memory."""
    return h.transpose(1, 2).unsqueeze(2)


def _from_channels_last(y: torch.Tensor) -> torch.Tensor:
    return y.squeeze(2).transpose(1, 2)


def conv(layer: nn.Module, h: torch.Tensor) -> torch.Tensor:
    """A ``Conv1d``/``ConvTranspose1d`` (or ``Identity``) of ``TemporalUnet`` on time-major ``h``."""
    if isinstance(layer, nn.Identity):
        return h
    transposed = isinstance(layer, nn.ConvTranspose1d)
    weight = layer.weight
    c_in, c_out, k = (weight.shape[0], weight.shape[1], weight.shape[2]) if transposed else \
        (weight.shape[1], weight.shape[0], weight.shape[2])
    if not isinstance(layer.padding, tuple) or layer.padding_mode != "zeros":
        raise ValueError(f"the time-major path runs zero-padded convolutions with integer padding, got padding="
                         f"{layer.padding!r}, padding_mode={layer.padding_mode!r}")
    (stride,), (padding,) = layer.stride, layer.padding
    plain = layer.dilation == (1,) and layer.groups == 1 and (not transposed or layer.output_padding == (0,))
    bias = layer.bias if layer.bias is not None else weight.new_zeros(c_out)
    if plain and k == 1 and stride == 1 and padding == 0 and not transposed:  # time-major, a 1x1 conv is a linear
        return F.linear(h, weight[:, :, 0], layer.bias)
    if plain and uses_product(c_in, c_out, k, h.shape[1]):
        h = h.contiguous()
        planner = conv_transpose_plan if transposed else conv_plan
        if torch.compiler.is_compiling():  # dynamo traces the pure function itself (and warns about the cache)
            planner = planner.__wrapped__
        plan = planner(h.shape[1], k, stride, padding)
        w = transpose_weight(weight, stride) if transposed else conv_weight(weight)
        return _BandedProduct.apply(h, w, bias, plan)
    return native_conv(layer, h)


def native_conv(layer: nn.Module, h: torch.Tensor) -> torch.Tensor:
    """The layer's own convolution (oneDNN) on the channels-last view of time-major ``h``."""
    x, w = _as_channels_last(h), layer.weight.unsqueeze(2)
    (stride,), (padding,) = layer.stride, layer.padding
    (dilation,), groups = layer.dilation, layer.groups
    if isinstance(layer, nn.ConvTranspose1d):
        (out_pad,) = layer.output_padding
        y = F.conv_transpose2d(x, w, layer.bias, (1, stride), (0, padding), (0, out_pad), groups, (1, dilation))
    else:
        y = F.conv2d(x, w, layer.bias, (1, stride), (0, padding), (1, dilation), groups)
    return _from_channels_last(y)


Conv = Callable[[nn.Module, torch.Tensor], torch.Tensor]
Act = Callable[[torch.Tensor], torch.Tensor]


def _conv_block(block: ConvBlock, h: torch.Tensor, conv: Conv, act: Act) -> torch.Tensor:
    y = conv(block.conv, h)
    norm = block.norm
    y = _from_channels_last(F.group_norm(_as_channels_last(y), norm.num_groups, norm.weight, norm.bias, norm.eps))
    return act(y)


def _residual_block(block: ResidualTemporalBlock, h: torch.Tensor, emb: torch.Tensor, conv: Conv,
                    act: Act) -> torch.Tensor:
    y = _conv_block(block.block1, h, conv, act)
    e = block.embed(emb)[:, None, :]
    if block.film:
        scale, shift = e.chunk(2, dim=2)
        y = y * (1 + scale) + shift
    else:
        y = y + e
    y = _conv_block(block.block2, y, conv, act)
    return y + conv(block.residual, h)


def forward(net: TemporalUnet, x: torch.Tensor, timesteps, cond=None, cond_mask=None, *, conv: Conv = conv,
            act: Act = mish) -> torch.Tensor:
    """``net(x, timesteps, cond, cond_mask)`` computed time-major (see the module docstring): the one walk of the
    network, with ``conv(layer, h)`` and ``act`` as ``TimeMajorUnet`` chooses them."""
    if x.ndim != 3 or x.shape[-1] != net.transition_dim:
        raise ValueError(f"expected x of shape (batch, horizon, {net.transition_dim}), got {tuple(x.shape)}")
    b, horizon, _ = x.shape
    net.check_horizon(horizon)
    emb = net.embed(timesteps, b, x.device, cond, cond_mask)

    def block(res, h):
        return _residual_block(res, h, emb, conv, act)

    h = x
    skips = []
    for res1, res2, down in net.downs:
        h = block(res2, block(res1, h))
        skips.append(h)
        h = conv(down, h)
    h = block(net.mid2, block(net.mid1, h))
    for res1, res2, up in net.ups:
        h = torch.cat([h, skips.pop()], dim=2)
        h = conv(up, block(res2, block(res1, h)))
    head_block, head_conv = net.head
    return conv(head_conv, _conv_block(head_block, h, conv, act))


def static_shape(x: torch.Tensor) -> tuple[int, ...]:
    """Python ints: a trace (one per input shape, see methods.accel.denoiser) then holds the sizes, pads and tap
    ranges as constants instead of recording the shape arithmetic as tensor ops (over a hundred per U-Net forward)."""
    return tuple(int(v) for v in x.shape)


class TimeMajorConv(nn.Module):
    """A ``Conv1d`` / ``ConvTranspose1d`` on time-major ``(batch, L, C_in)`` input, returning ``(batch, L_out,
    C_out)``, with its weight copied once: the input windows are one ``(batch * L_out, taps * C_in)`` matrix times
    the weight stored as ``(taps * C_in, C_out)`` (taps that only read zero padding left out), so the result is
    already time-major. A transposed convolution is one product then ``fold``. (The frozen convolutions of
    ``TimeMajorUnet``.)"""

    def __init__(self, conv: nn.Module):
        super().__init__()
        self.transposed = type(conv) is nn.ConvTranspose1d
        plain = conv.groups == 1 and conv.dilation == (1,) and conv.padding_mode == "zeros" and \
            not isinstance(conv.padding, str) and (not self.transposed or conv.output_padding == (0,))
        if type(conv) not in (nn.Conv1d, nn.ConvTranspose1d) or not plain:
            raise ValueError(f"TimeMajorConv supports groups=1, dilation=1, int zero padding; got {conv}")
        self.k, self.stride, self.pad = conv.kernel_size[0], conv.stride[0], conv.padding[0]
        w = conv.weight.detach()
        self.c_out = w.shape[1] if self.transposed else w.shape[0]
        # transposed (C_in, C_out, k) -> (C_in, C_out * k), fold's column order; else (C_out, C_in, k) -> (k, C_in,
        # C_out), so a range of taps is one slice
        self.register_buffer("weight", w.reshape(w.shape[0], -1).contiguous() if self.transposed
                             else w.permute(2, 1, 0).contiguous())
        b = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(self.c_out, dtype=w.dtype, device=w.device)
        self.register_buffer("bias", b)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        b, length, c_in = static_shape(h)
        if self.transposed:
            cols = torch.mm(h.reshape(b * length, c_in), self.weight).view(b, length, -1).transpose(1, 2)
            l_out = (length - 1) * self.stride - 2 * self.pad + self.k
            out = F.fold(cols, (1, l_out), (1, self.k), padding=(0, self.pad), stride=(1, self.stride))
            return (out.view(b, self.c_out, l_out) + self.bias[:, None]).transpose(1, 2).contiguous()
        l_out = (length + 2 * self.pad - self.k) // self.stride + 1
        j0 = max(0, self.pad - (l_out - 1) * self.stride)
        taps = min(self.k - 1, self.pad + length - 1) - j0 + 1
        left = self.pad - j0
        right = (l_out - 1) * self.stride + taps - left - length
        if left or right:
            h = F.pad(h, (0, 0, left, right))
        if taps == 1 and self.stride == 1:
            cols = h.reshape(b * l_out, c_in)
        else:
            cols = h.unfold(1, taps, self.stride).transpose(2, 3).reshape(b * l_out, taps * c_in)
        w = self.weight[j0:j0 + taps].reshape(taps * c_in, self.c_out)
        return torch.addmm(self.bias, cols, w).view(b, l_out, self.c_out)


class TimeMajorUnet(nn.Module):
    """A ``TemporalUnet`` run time-major: ``forward`` over the network's own blocks, same call signature, same
    function to float rounding. Trainable (default): the network's parameters through ``conv`` and the
    one-exponential ``mish``. ``frozen=True``: every convolution a ``TimeMajorConv`` holding a copy of its weight
    (taken at construction; the ``gemm`` backend builds one per trace and traces again when the weights change) and
    the native Mish."""

    def __init__(self, net: nn.Module, *, frozen: bool = False):
        super().__init__()
        self.net = net
        self.frozen = bool(frozen)
        if self.frozen:
            names = [name for name, m in net.named_modules() if type(m) in (nn.Conv1d, nn.ConvTranspose1d)]
            self.convs = nn.ModuleList(TimeMajorConv(net.get_submodule(n)) for n in names)
            self._index = {id(net.get_submodule(n)): i for i, n in enumerate(names)}

    def _frozen_conv(self, layer: nn.Module, h: torch.Tensor) -> torch.Tensor:
        return h if isinstance(layer, nn.Identity) else self.convs[self._index[id(layer)]](h)

    def forward(self, x: torch.Tensor, timesteps, cond: torch.Tensor | None = None,
                cond_mask: torch.Tensor | None = None) -> torch.Tensor:
        if self.frozen:
            return forward(self.net, x, timesteps, cond, cond_mask, conv=self._frozen_conv, act=F.mish)
        return forward(self.net, x, timesteps, cond, cond_mask)


@contextlib.contextmanager
def enabled(module: nn.Module, layout: str = "time_major") -> Iterator[None]:
    """Run every ``TemporalUnet`` inside ``module`` with ``layout`` for the duration of the block."""
    if layout not in LAYOUTS:
        raise ValueError(f"unet layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    nets = [m for m in module.modules() if isinstance(m, TemporalUnet)]
    # The U-Net does not know this layer: its instance's forward is replaced for the block by the trainable
    # TimeMajorUnet's (an instance attribute shadows the class method for nn.Module.__call__) and `layout` records
    # which one runs.
    before = [(n.layout, n.__dict__.get("forward")) for n in nets]
    for n in nets:
        n.layout = layout
        if layout == "time_major":
            n.__dict__["forward"] = TimeMajorUnet(n).forward
        else:
            n.__dict__.pop("forward", None)
    try:
        yield
    finally:
        for n, (old_layout, old_forward) in zip(nets, before):
            n.layout = old_layout
            if old_forward is None:
                n.__dict__.pop("forward", None)
            else:
                n.__dict__["forward"] = old_forward
