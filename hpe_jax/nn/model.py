"""ResNet backbone with three 66-bin heads (Hopenet / the paper's model), in Flax NNX. One module (~540
lines) on purpose: the layers, their convolution paths and BatchNorm modes are one network, read together.

The module tree follows torchvision's ResNet names (``conv1``, ``bn1``, ``layer1..4[i].conv1`` ...,
``downsample.conv`` / ``downsample.bn`` for torchvision's ``downsample.0`` / ``.1``) and Hopenet's head
names (``fc_yaw``, ``fc_pitch``, ``fc_roll``), so torchvision / Hopenet state dicts map 1:1
(:mod:`hpe_jax.harness.pretrained`). Kernels are HWIO.

Forward: ``latent, logits = model(images, train=...)`` with ``images`` NHWC float (ImageNet-normalised),
``latent`` the pooled vector after the last stage (2048-d for ResNet-50, 512-d for 18/34) and
``logits`` of shape ``[batch, 3, 66]`` in the order yaw, pitch, roll.

Details: docs/internals.md, ``hpe_jax.nn.model``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from hpe_jax.core.names import BN_MODES, CONV_PATHS, DEPTHS, NUM_BINS
from hpe_jax.nn import winograd
from hpe_jax.nn.xla_cpu import eigen_convolutions

ConvPath = Literal["auto", "lax", "im2col", "patch_grad", "hybrid"]
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}  # spec.DTYPE_NAMES


@dataclasses.dataclass(frozen=True)
class BNUse:
    """``use_running_average`` per BatchNorm role (True: running stats used and kept, eval mode)."""

    stem: bool  # the stem's bn1
    blocks: bool  # bn1 / bn2 / bn3 inside the residual blocks
    downsample: bool  # downsample.bn of the projection shortcuts

    @classmethod
    def of(cls, use_running_average: bool | BNUse) -> BNUse:
        if isinstance(use_running_average, BNUse):
            return use_running_average
        ura = bool(use_running_average)
        return cls(ura, ura, ura)


def bn_use_for(bn_mode: str) -> BNUse:
    """BatchNorm roles in training: ``"train"`` batch stats everywhere (running stats updated),
    ``"frozen"`` running stats everywhere (kept), ``"hopenet"`` block BNs frozen, stem and
    downsample BNs in train mode."""
    if bn_mode not in BN_MODES:
        raise ValueError(f"bn_mode must be one of {BN_MODES}, got {bn_mode!r}")
    if bn_mode == "hopenet":
        return BNUse(stem=False, blocks=True, downsample=False)
    return BNUse.of(bn_mode == "frozen")


def resolve_conv_path(conv_path: str) -> str:
    """``auto`` -> ``hybrid`` on CPU, ``lax`` on accelerators."""
    if conv_path not in CONV_PATHS:
        raise ValueError(f"conv_path must be one of {CONV_PATHS}, got {conv_path!r}")
    if conv_path == "auto":
        return "hybrid" if jax.default_backend() == "cpu" else "lax"
    return conv_path


def conv_lax(x, kernel, stride: int, padding: int):
    return jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), [(padding, padding)] * 2, dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def tap_slices(x, kh: int, kw: int, stride: int, padding: int) -> list:
    """The kh * kw strided slices of the padded input, ``[batch, ho, wo, cin]`` each, in the (i, j)
    order of the HWIO kernel: tap (i, j) is what kernel entry (i, j) meets at every output pixel."""
    if padding:
        x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    h, w = x.shape[1], x.shape[2]
    ho, wo = (h - kh) // stride + 1, (w - kw) // stride + 1
    return [
        x[:, i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :]
        for i in range(kh)
        for j in range(kw)
    ]


def patches(x, kh: int, kw: int, stride: int, padding: int):
    """im2col: ``[batch, ho, wo, kh * kw * cin]``, the :func:`tap_slices` concatenated.

    The patch channel order (i, j, c) matches ``kernel.reshape(kh * kw * cin, cout)`` in HWIO.
    """
    return jnp.concatenate(tap_slices(x, kh, kw, stride, padding), axis=-1)


def matmul_nhwc(x, kernel2d):
    """``[batch, h, w, k] @ [k, cout]`` as one 2-D matmul.

    Rank 2 on purpose: autodiff of a 4-D einsum contracts the weight gradient over (b, h, w), and
    XLA:CPU then writes the output gradient in a transposed layout first (3x slower:
    ``docs/performance.md``).
    """
    b, h, w, k = x.shape
    return (x.reshape(b * h * w, k) @ kernel2d).reshape(b, h, w, kernel2d.shape[1])


def conv_im2col(x, kernel, stride: int, padding: int):
    """The same convolution as :func:`conv_lax`, computed as patches + matmul."""
    kh, kw, cin, cout = kernel.shape
    if kh == 1 and kw == 1 and padding == 0:
        if stride > 1:
            x = x[:, ::stride, ::stride, :]
        return matmul_nhwc(x, kernel[0, 0])
    return matmul_nhwc(patches(x, kh, kw, stride, padding), kernel.reshape(kh * kw * cin, cout))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv_patch_grad(x, kernel, stride: int, padding: int):
    """:func:`conv_lax` forward with a custom weight gradient for XLA:CPU.

    Weight gradient: one 2-D matmul per kernel tap, ``tap(i, j)^T @ dy`` over the strided slice of
    the input that tap sees (:func:`tap_slices`); XLA:CPU's YNNPACK weight-gradient convolution is
    what is slow there (up to 3x: ``docs/performance.md``). Slices, not the concatenated 9x patches: no 9x
    copy is written at once.
    Input gradient: XLA's transposed convolution (the lhs transpose of :func:`conv_lax`), which
    XLA:CPU runs about as fast as the forward. The slices are rebuilt in the backward pass from the
    saved input, so the forward keeps nothing extra alive.
    """
    return conv_lax(x, kernel, stride, padding)


def _conv_patch_grad_fwd(x, kernel, stride, padding):
    return conv_lax(x, kernel, stride, padding), (x, kernel)


def _replicated(like):
    """The sharding of a sum over the batch under an explicit mesh (``None`` without one): a
    contraction over batch-sharded rows must name its output's sharding there."""
    mesh = jax.typeof(like).sharding.mesh
    return None if mesh.empty else NamedSharding(mesh, P())


def _sharding_of(like):
    """``like``'s sharding under an explicit mesh (``None`` without one), for a reshape that merges
    axes next to a sharded one: there it must name its output's sharding."""
    sharding = jax.typeof(like).sharding
    return None if sharding.mesh.empty else sharding


def _conv_patch_grad_bwd(stride, padding, res, dy):
    x, kernel = res
    kh, kw, cin, cout = kernel.shape
    dy2 = dy.reshape(-1, cout)
    out = _replicated(kernel)
    dw = jnp.stack(
        [jnp.matmul(tap.reshape(-1, cin).T, dy2, out_sharding=out) for tap in tap_slices(x, kh, kw, stride, padding)]
    ).reshape(kernel.shape)
    _, input_vjp = jax.vjp(lambda x_: conv_lax(x_, kernel, stride, padding), x)
    (dx,) = input_vjp(dy)
    return dx, dw.astype(kernel.dtype)


conv_patch_grad.defvjp(_conv_patch_grad_fwd, _conv_patch_grad_bwd)


# Input gradient of a 3x3, stride-2, padding-1 conv, one output phase per axis: input row 2a meets
# kernel row 1 at dy row a; input row 2a + 1 meets kernel row 2 at dy row a and kernel row 0 at dy
# row a + 1. Each phase's taps, ordered by the dy shift (0, 1) they meet.
_S2_PHASE_TAPS = ((1,), (2, 0))


def conv_s2_input_grad(dy, kernel, in_hw: tuple[int, int]):
    """The input gradient of ``conv_lax(x, kernel, 2, 1)`` (3x3 kernel) for ``x`` of spatial size
    ``in_hw``, as four stride-1 VALID convolutions of ``dy``, one per (row, column) phase of the
    input, interleaved. XLA's own transpose is a convolution with a 2x lhs dilation, which XLA:CPU
    runs without its Eigen kernels (1.2-1.7x slower: ``docs/performance.md``)."""
    n, ho, wo, _ = dy.shape
    dyp = jnp.pad(dy, ((0, 0), (0, 1), (0, 1), (0, 0)))  # dy row ho (zero) for the last odd row
    kt = jnp.swapaxes(kernel, 2, 3)  # [kh, kw, cout, cin]: dy -> dx

    def phase(rows, cols):
        k = jnp.stack([jnp.stack([kt[i, j] for j in cols]) for i in rows])
        return conv_lax(dyp[:, : ho + len(rows) - 1, : wo + len(cols) - 1], k, 1, 0)

    rows = [jnp.stack([phase(r, c) for c in _S2_PHASE_TAPS], axis=3) for r in _S2_PHASE_TAPS]
    dx = jnp.stack(rows, axis=2).reshape(n, 2 * ho, 2 * wo, kernel.shape[2], out_sharding=_sharding_of(dy))
    return dx[:, : in_hw[0], : in_hw[1]]  # an odd input size has no last odd row


@jax.custom_vjp
def conv_phase_dx(x, kernel):
    """``conv_lax(x, kernel, 2, 1)`` for a 3x3 kernel, with the input gradient computed by
    :func:`conv_s2_input_grad`; the weight gradient is lax's (Eigen's) own."""
    return conv_lax(x, kernel, 2, 1)


def _conv_phase_dx_fwd(x, kernel):
    return conv_lax(x, kernel, 2, 1), (x, kernel)


def _conv_phase_dx_bwd(res, dy):
    x, kernel = res
    _, kernel_vjp = jax.vjp(lambda k: conv_lax(x, k, 2, 1), kernel)
    (dw,) = kernel_vjp(dy)
    return conv_s2_input_grad(dy, kernel, x.shape[1:3]).astype(x.dtype), dw


conv_phase_dx.defvjp(_conv_phase_dx_fwd, _conv_phase_dx_bwd)


def conv_lax_phase_dx(x, kernel, stride: int, padding: int):
    """:func:`conv_phase_dx` where it applies (3x3, stride 2, padding 1), else :func:`conv_lax`."""
    if kernel.shape[:2] == (3, 3) and stride == 2 and padding == 1:
        return conv_phase_dx(x, kernel)
    return conv_lax(x, kernel, stride, padding)


def hybrid_path(kernel_shape, stride: int, in_hw: int, *, eigen_convs: bool | None = None) -> str:
    """The path the ``hybrid`` choice runs a conv with: ``lax``, ``phase_dx``, ``patch_grad`` or
    ``im2col`` (a 2-D matmul for 1x1 convs), for the convolutions XLA:CPU runs (``eigen_convs``, default: what
    :func:`hpe_jax.nn.xla_cpu.eigen_convolutions` says).

    Eigen convolutions (hpe_jax's default, :data:`hpe_jax.nn.xla_cpu.EIGEN_CONV_FLAG`): lax, except
    im2col where XLA's conv collapses on tiny maps, a 2-D matmul for 1x1 convs (lax's weight gradient
    transposes the activations inside a train step), and lax by output phase (``phase_dx``) for the
    input gradient of 3x3 stride-2 convs from 14 px. YNNPACK convolutions (jaxlib's own default): their
    weight gradient is what is slow, so patch_grad for the stem and 3x3 s1 above 8 px, im2col for the
    rest, a 2-D matmul for 1x1. The per-layer timings behind each threshold (``python -m
    benchmarks.conv_layers``): ``docs/performance.md``, "Convolution paths".
    """
    kh, kw, cin, cout = kernel_shape
    if eigen_convs is None:
        eigen_convs = eigen_convolutions()
    if not eigen_convs:
        if kh == 1 and kw == 1:
            return "im2col"
        if cin <= 4 or (stride == 1 and in_hw > 8):
            return "patch_grad"
        return "im2col"
    if kh == 1 and kw == 1:
        return "im2col"
    if cin <= 4:  # the stem
        return "lax"
    if stride == 1:
        return "lax" if in_hw >= 4 else "im2col"
    return "phase_dx" if in_hw >= 14 else "im2col"


def conv_hybrid(x, kernel, stride: int, padding: int):
    return CONV_FNS[hybrid_path(kernel.shape, stride, x.shape[1])](x, kernel, stride, padding)


CONV_FNS = {
    "lax": conv_lax,
    "im2col": conv_im2col,
    "patch_grad": conv_patch_grad,
    "phase_dx": conv_lax_phase_dx,
    "hybrid": conv_hybrid,
}


class Conv(nnx.Module):
    """Bias-free 2-D convolution with an HWIO kernel and a selectable computation path; in a model
    :func:`hpe_jax.nn.winograd.prepare` made ready for inference, an eligible one runs its ``winograd``
    kernel instead."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel_size: int,
        *,
        stride: int = 1,
        padding: int = 0,
        conv_path: str = "auto",
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        # torchvision's init: kaiming normal, fan_out, relu.
        init = jax.nn.initializers.variance_scaling(2.0, "fan_out", "normal")
        self.kernel = nnx.Param(init(rngs.params(), (kernel_size, kernel_size, in_ch, out_ch), jnp.float32))
        self.stride = stride
        self.padding = padding
        self.conv_path = resolve_conv_path(conv_path)
        self.dtype = dtype

    def __call__(self, x):
        packed = getattr(self, "winograd", None)  # set by winograd.prepare only
        if packed is not None:
            return winograd.conv3x3(x.astype(jnp.float32), packed.value)
        k = self.kernel.value.astype(self.dtype)
        return CONV_FNS[self.conv_path](x.astype(self.dtype), k, self.stride, self.padding)


def batch_moments(x):
    """Float32 per-channel mean and biased variance over every axis but the last (Flax's fast
    variance, E[x^2] - E[x]^2, clipped at 0)."""
    x = x.astype(jnp.float32)
    axes = tuple(range(x.ndim - 1))
    mean = jnp.mean(x, axes)
    return mean, jnp.maximum(jnp.mean(jnp.square(x), axes) - jnp.square(mean), 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def batch_norm_train(x, scale, bias, epsilon: float):
    """Batch-statistics normalisation ``(x - mean) / sqrt(var + eps) * scale + bias`` over every axis
    but the last, in float32, returned in ``x``'s dtype.

    A custom VJP, with the closed-form gradient: autodiff of the same formula writes ``x - mean``
    as a residual in the forward pass and needs more passes in the backward (a ResNet-50 train step
    about 4% slower: ``docs/performance.md``). The residual kept is ``x``,
    which the conv before it keeps alive for its own weight gradient anyway.
    """
    return _batch_norm_train_fwd(x, scale, bias, epsilon)[0]


def _batch_norm_train_fwd(x, scale, bias, epsilon):
    mean, var = batch_moments(x)
    inv = jax.lax.rsqrt(var + epsilon)
    y = (x.astype(jnp.float32) - mean) * (inv * scale) + bias
    return y.astype(x.dtype), (x, mean, inv, scale, bias)


def _batch_norm_train_bwd(epsilon, res, dy):
    x, mean, inv, scale, bias = res
    axes = tuple(range(x.ndim - 1))
    count = x.size // x.shape[-1]
    dy = dy.astype(jnp.float32)
    x_hat = (x.astype(jnp.float32) - mean) * inv
    dbias = jnp.sum(dy, axes)
    dscale = jnp.sum(dy * x_hat, axes)
    dx = (scale * inv) * (dy - dbias / count - x_hat * (dscale / count))
    return dx.astype(x.dtype), dscale.astype(scale.dtype), dbias.astype(bias.dtype)


batch_norm_train.defvjp(_batch_norm_train_fwd, _batch_norm_train_bwd)


class BatchNorm(nnx.BatchNorm):
    """``nnx.BatchNorm`` (same variables, same running-average update) whose batch-statistics mode
    runs :func:`batch_norm_train`; the running-average mode is Flax's own."""

    def __call__(self, x, use_running_average: bool | None = None, *, mask=None):
        if use_running_average is None:
            use_running_average = self.use_running_average
        if (
            use_running_average is not False
            or mask is not None
            or self.axis_name is not None
            or self.scale is None
            or self.bias is None
        ):  # Flax's own (and its error for None)
            return super().__call__(x, use_running_average=use_running_average, mask=mask)
        mean, var = jax.lax.stop_gradient(batch_moments(x))  # the same reductions: XLA computes them once
        self.mean[...] = self.momentum * self.mean[...] + (1 - self.momentum) * mean
        self.var[...] = self.momentum * self.var[...] + (1 - self.momentum) * var
        return batch_norm_train(x.astype(self.dtype or x.dtype), self.scale[...], self.bias[...], self.epsilon)


def batch_norm(num_features: int, dtype, rngs: nnx.Rngs) -> BatchNorm:
    # PyTorch momentum 0.1 == Flax momentum 0.9; torchvision eps 1e-5.
    return BatchNorm(num_features, momentum=0.9, epsilon=1e-5, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)


def relu(z):
    """``jax.nn.relu`` written as a select, for every ReLU of the ResNet.

    Same values (NaN and infinities included) except the sign of a zero, and a gradient of 1 rather
    than 0 where ``z`` is exactly 0. Why a select: XLA:CPU duplicates a ``max(z, 0)`` (one full-size
    operand) into every consumer, so each block's output fusion recomputed the BatchNorm and residual
    sums of every block before it in the stage; a select of two full-size operands is computed once, and
    its backward keeps a 1-byte mask (timings: docs/benchmarks/measurements.md, "ReLU as a select").
    """
    return jnp.where(z < 0, jnp.zeros((), z.dtype), z)


def residual_relu(y, shortcut):
    """``relu(y + shortcut)``, a residual block's output."""
    return relu(y + shortcut)


class Downsample(nnx.Module):
    """Projection shortcut (torchvision ``downsample.0`` conv, ``downsample.1`` bn)."""

    def __init__(self, in_ch, out_ch, stride, *, conv_path, dtype, rngs):
        self.conv = Conv(in_ch, out_ch, 1, stride=stride, conv_path=conv_path, dtype=dtype, rngs=rngs)
        self.bn = batch_norm(out_ch, dtype, rngs)

    def __call__(self, x, bn: BNUse):
        return self.bn(self.conv(x), use_running_average=bn.downsample)


class BasicBlock(nnx.Module):
    expansion = 1

    def __init__(self, in_ch, width, stride, *, conv_path, dtype, rngs):
        out_ch = width * self.expansion
        kw = dict(conv_path=conv_path, dtype=dtype, rngs=rngs)
        self.conv1 = Conv(in_ch, width, 3, stride=stride, padding=1, **kw)
        self.bn1 = batch_norm(width, dtype, rngs)
        self.conv2 = Conv(width, width, 3, padding=1, **kw)
        self.bn2 = batch_norm(width, dtype, rngs)
        needs_projection = stride != 1 or in_ch != out_ch
        self.downsample = nnx.data(Downsample(in_ch, out_ch, stride, **kw) if needs_projection else None)

    def __call__(self, x, bn: BNUse):
        ura = bn.blocks
        y = relu(self.bn1(self.conv1(x), use_running_average=ura))
        y = self.bn2(self.conv2(y), use_running_average=ura)
        shortcut = x if self.downsample is None else self.downsample(x, bn)
        return residual_relu(y, shortcut)


class Bottleneck(nnx.Module):
    """torchvision's Bottleneck (ResNet v1.5: the stride sits on the 3x3 conv)."""

    expansion = 4

    def __init__(self, in_ch, width, stride, *, conv_path, dtype, rngs):
        out_ch = width * self.expansion
        kw = dict(conv_path=conv_path, dtype=dtype, rngs=rngs)
        self.conv1 = Conv(in_ch, width, 1, **kw)
        self.bn1 = batch_norm(width, dtype, rngs)
        self.conv2 = Conv(width, width, 3, stride=stride, padding=1, **kw)
        self.bn2 = batch_norm(width, dtype, rngs)
        self.conv3 = Conv(width, out_ch, 1, **kw)
        self.bn3 = batch_norm(out_ch, dtype, rngs)
        needs_projection = stride != 1 or in_ch != out_ch
        self.downsample = nnx.data(Downsample(in_ch, out_ch, stride, **kw) if needs_projection else None)

    def __call__(self, x, bn: BNUse):
        ura = bn.blocks
        y = relu(self.bn1(self.conv1(x), use_running_average=ura))
        y = relu(self.bn2(self.conv2(y), use_running_average=ura))
        y = self.bn3(self.conv3(y), use_running_average=ura)
        shortcut = x if self.downsample is None else self.downsample(x, bn)
        return residual_relu(y, shortcut)


def max_pool_3x3_s2(x):
    """torchvision's MaxPool2d(3, stride 2, padding 1) (padding never wins the max).

    A running maximum over the 9 strided slices instead of ``lax.reduce_window``: the gradient of
    reduce_window (select_and_scatter) is slow on XLA:CPU — fwd + bwd at 224 px, batch 8: 264 ms vs
    68 ms. Same values; the gradient differs only where two window entries tie exactly (split
    instead of all to one), and after ReLU ties are zeros, whose ReLU gradient is 0 either way.
    """
    h, w = x.shape[1], x.shape[2]
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    out = None
    for i in range(3):
        for j in range(3):
            tap = xp[:, i : i + 2 * (ho - 1) + 1 : 2, j : j + 2 * (wo - 1) + 1 : 2, :]
            out = tap if out is None else jnp.maximum(out, tap)
    return out


class HeadPoseResNet(nnx.Module):
    """ResNet-{18,34,50} -> global average pool (the latent) -> three Dense(66) bin heads."""

    def __init__(
        self,
        depth: int = 50,
        *,
        num_bins: int = NUM_BINS,
        conv_path: str = "auto",
        dtype: str = "float32",
        rngs: nnx.Rngs,
    ):
        if depth not in DEPTHS:
            raise ValueError(f"depth must be one of {sorted(DEPTHS)}, got {depth!r}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        self.depth = depth
        cdtype = DTYPES[dtype]
        block_kind, counts = DEPTHS[depth]
        block_cls = Bottleneck if block_kind == "bottleneck" else BasicBlock
        kw = dict(conv_path=conv_path, dtype=cdtype, rngs=rngs)
        self.conv1 = Conv(3, 64, 7, stride=2, padding=3, **kw)
        self.bn1 = batch_norm(64, cdtype, rngs)
        in_ch = 64
        stages = []
        for i, (n, width) in enumerate(zip(counts, (64, 128, 256, 512))):
            blocks = []
            for b in range(n):
                stride = 2 if (i > 0 and b == 0) else 1
                blocks.append(block_cls(in_ch, width, stride, **kw))
                in_ch = width * block_cls.expansion
            stages.append(nnx.List(blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.latent_dim = in_ch
        # Heads stay float32: their softmax expectation is what the regression loss sees.
        self.fc_yaw = nnx.Linear(in_ch, num_bins, rngs=rngs)
        self.fc_pitch = nnx.Linear(in_ch, num_bins, rngs=rngs)
        self.fc_roll = nnx.Linear(in_ch, num_bins, rngs=rngs)
        self.compute_dtype = cdtype

    def embed(self, x, *, train: bool, use_running_average: bool | BNUse | None = None):
        """The latent: pooled features after the last stage, float32 ``[batch, latent_dim]``."""
        bn = BNUse.of((not train) if use_running_average is None else use_running_average)
        x = x.astype(self.compute_dtype)
        x = relu(self.bn1(self.conv1(x), use_running_average=bn.stem))
        x = max_pool_3x3_s2(x)
        for stage in (self.layer1, self.layer2, self.layer3, self.layer4):
            for block in stage:
                x = block(x, bn)
        return jnp.mean(x.astype(jnp.float32), axis=(1, 2))

    def heads(self, latent):
        """Logits ``[batch, 3, num_bins]`` (yaw, pitch, roll) from the latent."""
        return jnp.stack([self.fc_yaw(latent), self.fc_pitch(latent), self.fc_roll(latent)], axis=1)

    def __call__(self, x, *, train: bool, use_running_average: bool | BNUse | None = None):
        """``(latent, logits)``. ``use_running_average`` overrides BatchNorm's mode (default: not train),
        for every BN (a bool) or per role (a :class:`BNUse`, e.g. ``bn_use_for("hopenet")``)."""
        latent = self.embed(x, train=train, use_running_average=use_running_average)
        return latent, self.heads(latent)


def create_model(depth: int = 50, *, conv_path: str = "auto", dtype: str = "float32", seed: int = 0) -> HeadPoseResNet:
    return HeadPoseResNet(depth, conv_path=conv_path, dtype=dtype, rngs=nnx.Rngs(seed))


def abstract_split(depth: int, conv_path: str = "auto", dtype: str = "float32"):
    """``(graphdef, params, batch_stats)`` of the model's shapes, no arrays: built once per process and
    architecture (a ResNet-50's ~270 modules take ~1.3-1.6 s to trace on a CPU), and one graphdef, so
    every export of an architecture shares one jitted forward."""
    # One cache key however the arguments are spelt (positional, keyword, "auto").
    return _abstract_split(int(depth), resolve_conv_path(conv_path), dtype)


@functools.lru_cache(maxsize=8)
def _abstract_split(depth: int, conv_path: str, dtype: str):
    model = nnx.eval_shape(lambda: create_model(depth, conv_path=conv_path, dtype=dtype))
    return nnx.split(model, nnx.Param, nnx.BatchStat)
