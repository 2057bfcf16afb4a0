"""The step bounds' GEMM shapes are the convolutions' own arithmetic: their FLOP are what
torch's flop counter counts for the same ops, forward and backward, plain and transposed."""

import pytest
import torch
from torch import nn

from bench.step_bounds import Machine, Op, StepTimes, ops_of, step_times


@pytest.mark.parametrize(
    "layer",
    [
        nn.Conv2d(3, 16, 3, stride=2, padding=1),
        nn.Conv2d(16, 8, 5),
        nn.ConvTranspose2d(16, 8, 4, stride=2, padding=1),
    ],
    ids=["strided", "valid", "transposed"],
)
def test_a_convolutions_gemms_do_the_flop_torch_counts_for_it(layer):
    x = torch.rand(2, layer.in_channels, 12, 20, requires_grad=True)
    ops = ops_of(lambda: layer(x).square().sum().backward())
    convolutions = [op for op in ops if op.gemms]
    assert [op.name for op in convolutions] == ["aten.convolution", "aten.convolution_backward"]
    for op in convolutions:
        assert sum(2 * m * k * n for m, k, n in op.gemms) == op.flops > 0
    forward, backward = convolutions
    assert len(forward.gemms) == 1 and len(backward.gemms) == 2  # input and weight gradients


def test_an_op_is_bound_by_its_bytes_or_its_flop_whichever_takes_longer():
    machine = Machine(square_flops_per_s=1e9)
    machine._bandwidth = {1 << 16: 1e9, 1 << 20: 2e9}  # as if measured
    machine._rate = {(4, 4, 4): 1e6}
    ops = [
        Op("aten.relu", [], 1 << 20, 0),  # moves 1 MiB at 2 GB/s
        Op("aten.mm", [], 1 << 16, 10**9),  # 1 GFLOP at the square rate
        Op("aten.convolution", [(4, 4, 4)], 1 << 16, 128),  # 128 FLOP at its shape's rate
    ]
    relu, mm = (1 << 20) / 2e9, 1.0
    assert step_times(ops, machine) == StepTimes(
        # the convolution's 128 FLOP at the square rate take less than its 64 KiB at 1 GB/s
        roofline_s=pytest.approx(relu + mm + (1 << 16) / 1e9),
        # at its own shape's rate they take longer
        matmul_at_shape_s=pytest.approx(relu + mm + 128 / 1e6),
        flops=10**9 + 128,
    )
