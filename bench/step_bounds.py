"""A lower bound on a training step's time on this machine and a reference beside it, op by
op over the aten ops one step runs:

- roofline (a lower bound): each op takes at least its bytes read and written at the copy
  bandwidth measured at that footprint, or its FLOP at the square matmul's rate, whichever is
  longer; summed, the step no kernel could beat without fusing ops;
- matmul at shape (a reference, not a bound): the same, with each convolution taking what this
  machine's matmul takes for the GEMMs of its im2col form (forward, input and weight
  gradients). A direct convolution can beat it where those GEMMs are skinny (the steering CNNs'
  do); a step near it runs its convolutions as fast as the matmul would."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import flop_registry

from bench.harness import time_per_call

aten = torch.ops.aten
Gemm = tuple[int, int, int]  # (m, k, n): an (m x k) by (k x n) product
MIN_FOOTPRINT = 1 << 16
TIMING_S = 0.3


@dataclass(frozen=True)
class Op:
    name: str
    gemms: list[Gemm]  # empty: not a convolution
    nbytes: int  # every tensor it reads and writes, once
    flops: int


class Recorder(TorchDispatchMode):
    """Every aten op a block runs, with its bytes, FLOP and a convolution's GEMM shapes."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: list[Op] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        tensors = [t for t in tree_flatten((args, kwargs, out))[0] if isinstance(t, torch.Tensor)]
        packet = func._overloadpacket
        flops = (
            flop_registry[packet](*args, **kwargs, out_val=out) if packet in flop_registry else 0
        )
        self.ops.append(
            Op(
                str(packet),
                convolution_gemms(func, args),
                sum(t.numel() * t.element_size() for t in tensors),
                int(flops),
            )
        )
        return out


def convolution_gemms(func, args) -> list[Gemm]:
    """The GEMMs an im2col convolution (or its backward: input and weight gradients) is."""
    if func is aten.convolution.default:
        x, weight, stride, padding, transposed = args[0], args[1], args[3], args[4], args[6]
        grad = None
    elif func is aten.convolution_backward.default:
        grad, x, weight, transposed = args[0], args[1], args[2], args[7]
    else:
        return []
    n = x.shape[0]
    if transposed:  # weight (in, out, kh, kw): the input gradient of a convolution out -> in
        cin, cout, kh, kw = weight.shape
        m = n * x.shape[2] * x.shape[3]
        forward, backward = [(m, cin, cout * kh * kw)], [(m, cout * kh * kw, cin)]
        weight_grad = (cin, m, cout * kh * kw)
    else:
        cout, cin, kh, kw = weight.shape
        if grad is None:
            ho = (x.shape[2] + 2 * padding[0] - kh) // stride[0] + 1
            wo = (x.shape[3] + 2 * padding[1] - kw) // stride[1] + 1
        else:
            ho, wo = grad.shape[2], grad.shape[3]
        m, k = n * ho * wo, cin * kh * kw
        forward, backward = [(m, k, cout)], [(m, cout, k)]
        weight_grad = (cout, m, k)
    if grad is None:
        return forward
    mask = args[-1]  # which of input, weight and bias gradients are asked for
    return (backward if mask[0] else []) + ([weight_grad] if mask[1] else [])


class Machine:
    """This machine's copy bandwidth by footprint and matmul rate by shape, one thread as the
    caller set it, each measured once when first asked."""

    def __init__(self, square_flops_per_s: float):
        self.square = square_flops_per_s
        self._bandwidth: dict[int, float] = {}
        self._rate: dict[Gemm, float] = {}

    def bandwidth(self, nbytes: int) -> float:
        """Bytes per second read and written by a copy of `nbytes` in all."""
        size = max(MIN_FOOTPRINT, 1 << (max(nbytes, 1) - 1).bit_length())
        if size not in self._bandwidth:
            source, target = torch.rand(size // 8), torch.empty(size // 8)
            self._bandwidth[size] = size / time_per_call(
                lambda: target.copy_(source), min_time_s=TIMING_S
            )
        return self._bandwidth[size]

    def rate(self, gemm: Gemm) -> float:
        """FLOP per second of a float32 matmul of that shape."""
        if gemm not in self._rate:
            m, k, n = gemm
            a, b = torch.rand(m, k), torch.rand(k, n)
            self._rate[gemm] = 2 * m * k * n / time_per_call(lambda: a @ b, min_time_s=TIMING_S)
        return self._rate[gemm]


@dataclass(frozen=True)
class StepTimes:
    """A step's time at the roofline (a bound) and at the matmul at shape (a reference)."""

    roofline_s: float
    matmul_at_shape_s: float
    flops: int


def ops_of(step: Callable[[], None]) -> list[Op]:
    """The aten ops one call of `step` runs."""
    recorder = Recorder()
    with recorder:
        step()
    return recorder.ops


def step_times(ops: list[Op], machine: Machine) -> StepTimes:
    """The step's time at the roofline and at the matmul-at-shape reference."""
    roofline = at_shape = 0.0
    for op in ops:
        moving = op.nbytes / machine.bandwidth(op.nbytes)
        roofline += max(moving, op.flops / machine.square)
        computing = (
            sum(2 * m * k * n / machine.rate((m, k, n)) for m, k, n in op.gemms)
            if op.gemms
            else op.flops / machine.square
        )
        at_shape += max(moving, computing)
    return StepTimes(roofline, at_shape, sum(op.flops for op in ops))
