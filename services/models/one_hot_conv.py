"""The semantic steering CNN's first convolution, read straight from label ids.

A convolution of a one-hot map adds, at each output pixel, one weight column per kernel offset:
the column of the label under that offset. The CPU kernels below do exactly that (25 lookups of
F1 weights per pixel) instead of multiplying 13 one-hot channels, most of them zero, and its
weight gradient adds each output gradient into the columns it read. Both run in one thread, in a
fixed order, so training stays deterministic. On other devices the op is the dense convolution
of the one-hot map.

`one_hot_conv2d` is a torch operator with its autograd and its FLOP count registered: the count
is the dense convolution's, so `torch.utils.flop_counter` gives the model's FLOP whichever way
it runs.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import Tensor
from torch.utils.flop_counter import conv_flop_count, register_flop_formula


def one_hot(ids: Tensor, num_classes: int) -> Tensor:
    """(N, H, W) int class ids -> (N, K, H, W) float one-hot, channels last in memory (the
    layout the convolutions run fastest in on CPU): each pixel's row of the identity matrix."""
    identity = torch.eye(num_classes, device=ids.device)
    return F.embedding(ids.long(), identity).permute(0, 3, 1, 2)


@njit(cache=True, nogil=True, boundscheck=False)
def _runs(frame, starts, counts):  # pragma: no cover (compiled)
    """Each row's runs of one label: row r's q-th run spans starts[r, q] to starts[r, q + 1];
    counts[r] runs."""
    height, width = frame.shape
    for r in range(height):
        q = 0
        starts[r, 0] = 0
        for x in range(1, width):
            if frame[r, x] != frame[r, x - 1]:
                q += 1
                starts[r, q] = x
        starts[r, q + 1] = width
        counts[r] = q + 1


@njit(cache=True, nogil=True, boundscheck=False)
def _forward(ids, table, changes, kh, kw, bias, out):  # pragma: no cover (compiled)
    """out[0, n, i, j] = bias + the sum over offsets (dy, dx) of the weight row
    table[(dy * kw + dx) * K + ids[n, i + dy, j + dx]]; out[1 + c] the same with each row of
    label c plus its row of `changes` (when out has more than one group; a label absent from
    the rows output row i reads leaves that row of its group the base row). A run of one label
    in input row i + dy adds one row to a span of output row i: a difference array takes each
    span as two adds, and its running sum (float64) gives the row."""
    n_frames, height, width = ids.shape
    classes, channels = table.shape[0] // (kh * kw), table.shape[1]
    groups, wo = out.shape[0] - 1, width - kw + 1
    starts = np.empty((height, width + 1), np.int64)
    counts = np.empty(height, np.int64)
    steps = np.zeros((1 + groups, wo + 1, channels), np.float64)  # zeroed again once read
    row_out = np.empty((wo, channels), np.float64)
    total = np.empty(channels, np.float64)  # each channel's running sum along the row
    touched = np.empty(groups, np.bool_)  # a label of rows i to i + kh - 1: its group differs
    for n in range(n_frames):
        _runs(ids[n], starts, counts)
        for i in range(height - kh + 1):
            touched[:] = False
            for dy in range(kh):
                r = i + dy
                for q in range(counts[r]):
                    start, end = starts[r, q], starts[r, q + 1]
                    label = ids[n, r, start]
                    for dx in range(kw):
                        lo, hi = max(start - dx, 0), min(end - dx, wo)
                        if hi > lo:
                            row = (dy * kw + dx) * classes + label
                            for o in range(channels):
                                steps[0, lo, o] += table[row, o]
                                steps[0, hi, o] -= table[row, o]
                            if groups:
                                touched[label] = True
                                for o in range(channels):
                                    steps[1 + label, lo, o] += changes[row, o]
                                    steps[1 + label, hi, o] -= changes[row, o]
            # along the row, every channel at once: the writes run along memory
            for o in range(channels):
                total[o] = bias[o]
            for j in range(wo):
                for o in range(channels):
                    total[o] += steps[0, j, o]
                    row_out[j, o] = total[o]
                    out[0, n, i, j, o] = total[o]
            steps[0] = 0.0
            for c in range(groups):
                if not touched[c]:
                    out[1 + c, n, i] = out[0, n, i]
                    continue
                total[:] = 0.0
                for j in range(wo):
                    for o in range(channels):
                        total[o] += steps[1 + c, j, o]
                        out[1 + c, n, i, j, o] = row_out[j, o] + total[o]
                steps[1 + c] = 0.0


@njit(cache=True, nogil=True, boundscheck=False)
def _weight_grad(ids, grad, kh, kw, table):  # pragma: no cover (compiled)
    """Each weight row `_forward` reads gets the sum of the output gradients it fed: over a run
    of one label, a difference of the gradient row's running sums (float64)."""
    n_frames, height, width = ids.shape
    classes, channels = table.shape[0] // (kh * kw), table.shape[1]
    wo = width - kw + 1
    starts = np.empty((height, width + 1), np.int64)
    counts = np.empty(height, np.int64)
    sums = np.zeros((wo + 1, channels), np.float64)
    acc = np.zeros(table.shape, np.float64)
    for n in range(n_frames):
        _runs(ids[n], starts, counts)
        for i in range(height - kh + 1):
            for j in range(wo):
                for o in range(channels):
                    sums[j + 1, o] = sums[j, o] + grad[n, i, j, o]
            for dy in range(kh):
                r = i + dy
                for q in range(counts[r]):
                    start, end = starts[r, q], starts[r, q + 1]
                    base = dy * kw * classes + ids[n, r, start]
                    for dx in range(kw):
                        lo, hi = max(start - dx, 0), min(end - dx, wo)
                        if hi > lo:
                            row = base + dx * classes
                            for o in range(channels):
                                acc[row, o] += sums[hi, o] - sums[lo, o]
    for row in range(table.shape[0]):
        for o in range(channels):
            table[row, o] = acc[row, o]


def check_ids(ids: Tensor, num_classes: int) -> None:
    if ids.dim() != 3 or ids.dtype.is_floating_point or ids.dtype == torch.bool:
        raise ValueError(f"label ids must be (N, H, W) integers, not {ids.dtype} {list(ids.shape)}")
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= num_classes):
        low, high = int(ids.min()), int(ids.max())
        raise ValueError(f"label ids must lie in [0, {num_classes}): got {low} to {high}")


# The ops: a dense default for every device, the kernels on CPU, and autograd. Registered with
# torch.library's Library, not its custom_op decorator, which would load torch._dynamo into
# every process that calls them.
_LIBRARY = torch.library.Library("slr", "DEF")
_LIBRARY.define("one_hot_conv2d(Tensor ids, Tensor weight, Tensor bias) -> Tensor")
_LIBRARY.define("one_hot_conv2d_weight_grad(Tensor ids, Tensor grad, Tensor weight) -> Tensor")


def one_hot_conv2d(ids: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """conv2d(one_hot(ids, K), weight, bias), stride 1, no padding: ids (N, H, W), weight
    (O, K, KH, KW), bias (O,) -> (N, O, H - KH + 1, W - KW + 1), channels last in memory."""
    return torch.ops.slr.one_hot_conv2d(ids, weight, bias)


def _one_hot_conv2d_dense(ids: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    check_ids(ids, weight.shape[1])
    return F.conv2d(one_hot(ids, weight.shape[1]), weight, bias)


def weight_rows(weight: Tensor) -> np.ndarray:
    """(O, K, KH, KW) -> the kernels' table: row (dy * KW + dx) * K + k is the weight column
    label k meets at offset (dy, dx)."""
    channels, classes, kh, kw = weight.shape
    rows = weight.detach().permute(2, 3, 1, 0).reshape(kh * kw * classes, channels)
    return rows.contiguous().numpy()


def _one_hot_conv2d_cpu(ids: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    check_ids(ids, weight.shape[1])
    channels, _, kh, kw = weight.shape
    n, h, w = ids.shape
    out = torch.empty((1, n, h - kh + 1, w - kw + 1, channels), dtype=torch.float32)
    table = weight_rows(weight)
    _forward(ids.contiguous().numpy(), table, table[:0], kh, kw, bias.detach().numpy(),
             out.numpy())  # fmt: skip
    return out[0].permute(0, 3, 1, 2)


def _weight_grad_dense(ids: Tensor, grad: Tensor, weight: Tensor) -> Tensor:
    return torch.nn.grad.conv2d_weight(one_hot(ids, weight.shape[1]), weight.shape, grad)


def _weight_grad_cpu(ids: Tensor, grad: Tensor, weight: Tensor) -> Tensor:
    channels, classes, kh, kw = weight.shape
    rows = grad.permute(0, 2, 3, 1).contiguous()  # (N, Ho, Wo, O): a channels-last view
    table = torch.empty((kh * kw * classes, channels), dtype=torch.float32)
    _weight_grad(ids.contiguous().numpy(), rows.numpy(), kh, kw, table.numpy())
    return table.view(kh, kw, classes, channels).permute(3, 2, 0, 1).contiguous()


def _setup(ctx, inputs, output) -> None:
    ids, weight, _ = inputs
    ctx.save_for_backward(ids, weight)


def _backward(ctx, grad: Tensor) -> tuple[None, Tensor | None, Tensor | None]:
    ids, weight = ctx.saved_tensors
    _, needs_weight, needs_bias = ctx.needs_input_grad
    weight_grad = None
    if needs_weight:
        weight_grad = torch.ops.slr.one_hot_conv2d_weight_grad(ids, grad, weight)
    return None, weight_grad, grad.sum((0, 2, 3)) if needs_bias else None


_LIBRARY.impl("one_hot_conv2d", _one_hot_conv2d_dense, "CompositeExplicitAutograd")
_LIBRARY.impl("one_hot_conv2d", _one_hot_conv2d_cpu, "CPU")
_LIBRARY.impl("one_hot_conv2d_weight_grad", _weight_grad_dense, "CompositeExplicitAutograd")
_LIBRARY.impl("one_hot_conv2d_weight_grad", _weight_grad_cpu, "CPU")
torch.library.register_autograd("slr::one_hot_conv2d", _backward, setup_context=_setup)


def perturbed_one_hot_conv2d(ids: Tensor, weight: Tensor, bias: Tensor, changes: Tensor) -> Tensor:
    """`one_hot_conv2d(ids, weight, bias)` and, for each label c, the same with label c's
    weights `weight[:, c]` changed by `changes[:, c]`, stacked: (K + 1, N, O, Ho, Wo), each
    channels last in memory. On CPU, without autograd (label removal and camouflage)."""
    check_ids(ids, weight.shape[1])
    channels, classes, kh, kw = weight.shape
    n, h, w = ids.shape
    out = torch.empty((1 + classes, n, h - kh + 1, w - kw + 1, channels), dtype=torch.float32)
    _forward(ids.contiguous().numpy(), weight_rows(weight), weight_rows(changes), kh, kw,
             bias.detach().numpy(), out.numpy())  # fmt: skip
    return out.permute(0, 1, 4, 2, 3)


def _dense_shape(ids_shape: list[int], w_shape: list[int]) -> list[int]:
    return [ids_shape[0], w_shape[1], *ids_shape[1:]]


@register_flop_formula(torch.ops.slr.one_hot_conv2d)
def _forward_flop(ids_shape, w_shape, bias_shape, *args, out_shape=None, **kwargs) -> int:
    return conv_flop_count(_dense_shape(ids_shape, w_shape), w_shape, out_shape)


@register_flop_formula(torch.ops.slr.one_hot_conv2d_weight_grad)
def _weight_grad_flop(ids_shape, grad_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
    return conv_flop_count(_dense_shape(ids_shape, w_shape), w_shape, grad_shape)


def compile_kernels() -> None:
    """Compiles the kernels into numba's cache for the id types slr passes (uint8 from a
    remapping, int64 in label removal), so that no command stops to compile them."""
    weight = torch.zeros(5, 2, 5, 5, requires_grad=True)
    bias = torch.zeros(5, requires_grad=True)
    for dtype in (torch.uint8, torch.int64):
        ids = torch.zeros(1, 5, 5, dtype=dtype)
        one_hot_conv2d(ids, weight, bias).sum().backward()
        perturbed_one_hot_conv2d(ids, weight, bias, weight.detach())
