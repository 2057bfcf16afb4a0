import pytest
import torch
import torch.nn.functional as F

from services.models import steering_cnn
from services.models.relu_max_pool import _dense, _dense_backward, relu_max_pool2d
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig


def activations(n: int, c: int, h: int, w: int, channels_last: bool) -> torch.Tensor:
    """Random values with the windows pooling has to get right: ties, all negative, zeros, a
    NaN, infinities."""
    x = torch.randn(n, c, h, w, generator=torch.Generator().manual_seed(h * w))
    x[0, 0, 0:2, 0:2] = 2.0  # a tie of four: the first wins
    x[0, 1, 0:2, 0:2] = torch.tensor([[1.0, 3.0], [3.0, -1.0]])  # a tie of two
    x[0, 0, 2:4, 2:4] = -1.0  # all negative: ReLU's 0, no gradient
    x[1, 0, 0:2, 2:4] = 0.0  # all zero
    x[1, 1, 2, 2:4] = float("nan")  # NaN passes through ReLU, and the last one wins
    x[1, 1, 0:2, 0:2] = torch.tensor([[float("inf"), -float("inf")], [1.0, 0.0]])
    x[0, 2, 4:6, 4:6] = -float("inf")
    return x.to(memory_format=torch.channels_last) if channels_last else x.contiguous()


@pytest.mark.parametrize("channels_last", [True, False])
@pytest.mark.parametrize(("h", "w"), [(8, 12), (9, 11)])
def test_it_is_relu_then_max_pooling_to_the_last_bit_and_so_is_its_gradient(channels_last, h, w):
    x = activations(2, 3, h, w, channels_last)
    ours, theirs = x.clone().requires_grad_(), x.clone().requires_grad_()
    out, expected = relu_max_pool2d(ours), F.max_pool2d(F.relu(theirs), 2)
    grad = torch.randn(expected.shape, generator=torch.Generator().manual_seed(1))
    out.backward(grad)
    expected.backward(grad)

    torch.testing.assert_close(out, expected, rtol=0, atol=0, equal_nan=True)
    assert out.stride() == expected.stride()  # the same memory format as torch gives
    assert torch.equal(ours.grad, theirs.grad)
    assert ours.grad.stride() == theirs.grad.stride()
    assert out[0, 0, 0, 0] == 2 and ours.grad[0, 0, 0, 0] == grad[0, 0, 0, 0]
    assert ours.grad[0, 0, 0:2, 0:2].flatten()[1:].eq(0).all()  # the first of a tie only
    assert out[1, 1, 1, 1].isnan() and ours.grad[1, 1, 2, 3] == grad[1, 1, 1, 1]


@pytest.mark.parametrize("channels_last", [True, False])
def test_a_view_of_either_layout_pools_into_the_layout_torch_gives(channels_last):
    x = activations(2, 3, 10, 13, channels_last)
    ours, theirs = x.clone().requires_grad_(), x.clone().requires_grad_()
    view, its_view = ours[:, :, 1:, 1:], theirs[:, :, 1:, 1:]  # contiguous in neither layout
    out, expected = relu_max_pool2d(view), F.max_pool2d(F.relu(its_view), 2)
    torch.testing.assert_close(out, expected, rtol=0, atol=0, equal_nan=True)
    assert out.stride() == expected.stride()
    grad = torch.randn(expected.shape, generator=torch.Generator().manual_seed(3))
    out.backward(grad)
    expected.backward(grad)
    assert torch.equal(ours.grad, theirs.grad)


def test_the_dense_path_other_devices_take_gives_the_same():
    x = activations(2, 3, 9, 11, channels_last=True)
    expected = x.clone().requires_grad_()
    pooled = F.max_pool2d(F.relu(expected), 2)
    grad = torch.randn(pooled.shape, generator=torch.Generator().manual_seed(2))
    pooled.backward(grad)
    out, winner = _dense(x)
    torch.testing.assert_close(out, pooled, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(_dense_backward(grad, winner, x), expected.grad)


def test_the_steering_cnn_trains_the_same_through_the_fused_layers_as_through_its_modules(
    monkeypatch,
):
    ids = torch.randint(0, 13, (4, 44, 100), generator=torch.Generator().manual_seed(3))
    rgb = torch.rand(4, 3, 44, 100, generator=torch.Generator().manual_seed(4))
    for config, inputs in ((SteeringCNNConfig.semantic(13, 44, 100), ids),
                           (SteeringCNNConfig.rgb(44, 100), rgb)):  # fmt: skip
        grads = []
        for fused in ((2, 5, 8), ()):
            monkeypatch.setattr(steering_cnn, "RELU_BEFORE_POOL", fused)
            torch.manual_seed(0)
            model = SteeringCNN(config)
            model(inputs).square().sum().backward()
            grads.append([p.grad for p in model.parameters()])
        assert all(torch.equal(a, b) for a, b in zip(*grads, strict=True))


def test_the_steering_cnn_stops_between_a_relu_and_its_pooling_when_asked():
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.rgb(44, 100)).eval()
    rgb = torch.rand(2, 3, 44, 100)
    with torch.no_grad():
        relu = model.run(rgb, last=8)  # Grad-CAM's layer 7 and its ReLU, not pooled
        assert torch.equal(relu, F.relu(model.run(rgb, last=7)))
        assert torch.equal(model.run(relu, first=9), model(rgb).unsqueeze(1))


def test_other_than_float32_batches_of_maps_are_refused():
    with pytest.raises(ValueError, match=r"takes \(N, C, H, W\) float32, got torch.float64"):
        relu_max_pool2d(torch.zeros(1, 2, 4, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"got torch.float32 torch.Size\(\[2, 4, 4\]\)"):
        relu_max_pool2d(torch.zeros(2, 4, 4))
