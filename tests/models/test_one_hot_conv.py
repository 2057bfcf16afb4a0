import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from services.models.one_hot_conv import one_hot, one_hot_conv2d
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig


def label_map(rng: np.random.Generator, n: int, h: int, w: int, k: int) -> torch.Tensor:
    """Blocks of one label beside single-pixel runs, like a semantic map's regions and lines."""
    blocks = np.repeat(np.repeat(rng.integers(0, k, (n, h // 6 + 1, w // 6 + 1)), 6, 1), 6, 2)
    ids = blocks[:, :h, :w].copy()
    ids[:, :, ::7] = rng.integers(0, k, (n, h, len(range(0, w, 7))))
    return torch.from_numpy(ids.astype(np.uint8))


@pytest.mark.parametrize(("classes", "channels", "kernel"), [(13, 5, (5, 5)), (4, 7, (3, 2))])
def test_it_is_the_convolution_of_the_one_hot_map_and_so_are_its_gradients(
    classes, channels, kernel
):
    rng = np.random.default_rng(0)
    ids = label_map(rng, 3, 30, 41, classes)
    weight = torch.randn(channels, classes, *kernel, dtype=torch.float64)
    bias = torch.randn(channels, dtype=torch.float64)
    grad = torch.randn(3, channels, 31 - kernel[0], 42 - kernel[1], dtype=torch.float64)
    # the float64 reference, then the op in float32
    w64, b64 = weight.clone().requires_grad_(), bias.clone().requires_grad_()
    expected = F.conv2d(one_hot(ids, classes).double(), w64, b64)
    expected.backward(grad)
    w32, b32 = weight.float().requires_grad_(), bias.float().requires_grad_()
    out = one_hot_conv2d(ids, w32, b32)
    out.backward(grad.float())

    assert out.shape == expected.shape
    assert out.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out.double(), expected.detach(), rtol=0, atol=1e-5)
    torch.testing.assert_close(w32.grad.double(), w64.grad, rtol=1e-6, atol=1e-4)
    torch.testing.assert_close(b32.grad.double(), b64.grad, rtol=1e-6, atol=1e-4)


def test_the_steering_cnn_reads_label_ids_as_their_one_hot_map():
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.semantic()).eval()
    ids = label_map(np.random.default_rng(1), 2, 88, 200, 13)
    with torch.no_grad():
        torch.testing.assert_close(model(ids), model(one_hot(ids, 13)), rtol=0, atol=1e-5)


def test_the_flop_counter_counts_the_dense_convolution():
    ids = label_map(np.random.default_rng(2), 2, 20, 30, 13)
    weight = torch.randn(5, 13, 5, 5, requires_grad=True)
    bias = torch.zeros(5, requires_grad=True)
    with FlopCounterMode(display=False) as counted:
        one_hot_conv2d(ids, weight, bias).sum().backward()
    with FlopCounterMode(display=False) as dense:
        F.conv2d(one_hot(ids, 13), weight, bias).sum().backward()
    assert (
        counted.get_total_flops() == dense.get_total_flops() == 2 * 2 * (2 * 5 * 13 * 25 * 16 * 26)
    )


def test_ids_outside_the_label_set_or_not_integers_are_refused():
    weight, bias = torch.randn(5, 13, 5, 5), torch.zeros(5)
    with pytest.raises(ValueError, match=r"label ids must lie in \[0, 13\): got 0 to 13"):
        one_hot_conv2d(torch.tensor([[[0, 13] * 5] * 6]), weight, bias)
    with pytest.raises(ValueError, match="must be \\(N, H, W\\) integers, not torch.float32"):
        one_hot_conv2d(torch.zeros(1, 6, 10), weight, bias)
