"""The steering CNN's ReLU and 2x2 max-pooling (Fig. 2's layers 2-3, 5-6 and 8-9) as one op.

ReLU is monotone, so relu(max(window)) is max(relu(window)) exactly, and the window's first
largest value is the one both orders pick, so the output and the gradient are torch's to the
last bit. torch's CPU max-pooling runs a few nanoseconds per element at the handful of channels
these layers have, slower than the convolutions around them; the kernel below reads each window
once, keeps which of its four values won, and the backward pass sends each output gradient to
that value. On other devices the op is torch's ReLU then max-pooling.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import Tensor
from torch._prims_common import suggest_memory_format  # the rule torch's own ops follow

NO_WINNER = -1  # a window whose values are all <= 0: ReLU sends no gradient back to it


@njit(cache=True, nogil=True, boundscheck=False)
def _forward(x, out, winner):  # pragma: no cover (compiled)
    """x (N, H, W, C) in any strides; out and winner (N, H // 2, W // 2, C): the window's
    largest value through ReLU, and where in the window it lay (dy * 2 + dx), or NO_WINNER
    where ReLU's gradient is 0 (a largest value <= 0).
    Selects, not branches: which value wins is data the processor cannot predict."""
    n, ho, wo, c = out.shape
    for b in range(n):
        for i in range(ho):
            top, bottom = x[b, 2 * i], x[b, 2 * i + 1]
            for j in range(wo):
                for k in range(c):
                    v0, v1 = top[2 * j, k], top[2 * j + 1, k]
                    v2, v3 = bottom[2 * j, k], bottom[2 * j + 1, k]
                    best, at = v0, np.int8(0)
                    take = v1 > best  # strictly: the first of equal values wins, as in torch
                    best, at = (v1, np.int8(1)) if take else (best, at)
                    take = v2 > best
                    best, at = (v2, np.int8(2)) if take else (best, at)
                    take = v3 > best
                    best, at = (v3, np.int8(3)) if take else (best, at)
                    positive = best > 0
                    out[b, i, j, k] = best if positive else np.float32(0)
                    winner[b, i, j, k] = at if positive else np.int8(NO_WINNER)
                    total = v0 + v1 + v2 + v3  # NaN for a NaN, or infinities of both signs
                    if total != total:
                        for q, value in enumerate((v0, v1, v2, v3)):
                            if value != value:  # torch's rule: the last NaN wins, and ReLU
                                out[b, i, j, k] = value  # passes it and its gradient on
                                winner[b, i, j, k] = q


@njit(cache=True, nogil=True, boundscheck=False)
def _backward(grad, winner, grad_in):  # pragma: no cover (compiled)
    """grad and winner (N, Ho, Wo, C); grad_in (N, H, W, C): each window's four values get
    the output gradient at the winner and 0 elsewhere (the windows do not overlap)."""
    n, ho, wo, c = grad.shape
    zero = np.float32(0)
    for b in range(n):
        for i in range(ho):
            top, bottom = grad_in[b, 2 * i], grad_in[b, 2 * i + 1]
            for j in range(wo):
                for k in range(c):
                    at, g = winner[b, i, j, k], grad[b, i, j, k]
                    top[2 * j, k] = g if at == 0 else zero
                    top[2 * j + 1, k] = g if at == 1 else zero
                    bottom[2 * j, k] = g if at == 2 else zero
                    bottom[2 * j + 1, k] = g if at == 3 else zero


_LIBRARY = torch.library.Library("slr", "FRAGMENT")
_LIBRARY.define("relu_max_pool2d(Tensor x) -> (Tensor, Tensor)")
_LIBRARY.define("relu_max_pool2d_backward(Tensor grad, Tensor winner, Tensor x) -> Tensor")


def relu_max_pool2d(x: Tensor) -> Tensor:
    """max_pool2d(relu(x), 2): (N, C, H, W) float32 -> (N, C, H // 2, W // 2), in x's memory
    format."""
    out, _ = torch.ops.slr.relu_max_pool2d(x)
    return out


def memory_format(x: Tensor) -> torch.memory_format:
    """The layout torch's own pooling gives x's output and gradient: by its strides' order,
    whether contiguous or a view."""
    return suggest_memory_format(x)


def _dense(x: Tensor) -> tuple[Tensor, Tensor]:
    return F.max_pool2d(F.relu(x), 2, return_indices=True)


def _dense_backward(grad: Tensor, winner: Tensor, x: Tensor) -> Tensor:
    """What autograd does through torch's ReLU and max-pooling (winner: the pooling's indices)."""
    relu = F.relu(x)
    pooled = torch.ops.aten.max_pool2d_with_indices_backward(
        grad, relu, [2, 2], [2, 2], [0, 0], [1, 1], False, winner
    )
    return torch.ops.aten.threshold_backward(pooled, relu, 0)


def _pooled(x: Tensor, dtype: torch.dtype) -> Tensor:
    n, c, h, w = x.shape
    return torch.empty((n, c, h // 2, w // 2), dtype=dtype, memory_format=memory_format(x))


def nhwc(x: Tensor) -> np.ndarray:
    """The (N, H, W, C) view of an (N, C, H, W) tensor, as numpy, no copy."""
    return x.detach().permute(0, 2, 3, 1).numpy()


def _cpu(x: Tensor) -> tuple[Tensor, Tensor]:
    if x.dim() != 4 or x.dtype != torch.float32:
        raise ValueError(f"relu_max_pool2d takes (N, C, H, W) float32, got {x.dtype} {x.shape}")
    out, winner = _pooled(x, x.dtype), _pooled(x, torch.int8)
    _forward(nhwc(x), nhwc(out), nhwc(winner))
    return out, winner


def _cpu_backward(grad: Tensor, winner: Tensor, x: Tensor) -> Tensor:
    grad_in = torch.empty_like(x, memory_format=memory_format(x))
    _backward(nhwc(grad), nhwc(winner), nhwc(grad_in))
    h, w = winner.shape[-2:]
    grad_in[:, :, 2 * h :] = 0  # the row and column an odd size leaves out of every window
    grad_in[:, :, :, 2 * w :] = 0
    return grad_in


def _setup(ctx, inputs, output) -> None:
    (x,) = inputs
    _, winner = output
    ctx.save_for_backward(winner, x)
    ctx.mark_non_differentiable(winner)


def _grad(ctx, grad: Tensor, _winner_grad: Tensor | None) -> Tensor:
    winner, x = ctx.saved_tensors
    return torch.ops.slr.relu_max_pool2d_backward(grad, winner, x)


_LIBRARY.impl("relu_max_pool2d", _dense, "CompositeExplicitAutograd")
_LIBRARY.impl("relu_max_pool2d", _cpu, "CPU")
_LIBRARY.impl("relu_max_pool2d_backward", _dense_backward, "CompositeExplicitAutograd")
_LIBRARY.impl("relu_max_pool2d_backward", _cpu_backward, "CPU")
torch.library.register_autograd("slr::relu_max_pool2d", _grad, setup_context=_setup)


def compile_kernels() -> None:
    """Compiles the kernels into numba's cache for both memory formats the steering CNN's
    layers hand it, so that no command stops to compile them."""
    for x in (torch.ones(1, 2, 4, 4), torch.ones(1, 4, 4, 2).permute(0, 3, 1, 2)):
        x.requires_grad_(True)
        relu_max_pool2d(x).sum().backward()
