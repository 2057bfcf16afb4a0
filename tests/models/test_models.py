import torch
from torch import nn

from services.models.control import ControlConfig, ControlNet
from services.models.one_hot_conv import one_hot
from services.models.perception import PerceptionConfig, PerceptionNet
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig


def test_fig2_rgb_network_layers_and_shapes():
    model = SteeringCNN(SteeringCNNConfig.rgb())
    convs = {n: model.layer(n) for n in (1, 4, 7)}
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs.values()] == [
        (3, 3, (5, 5), (1, 1)),
        (3, 3, (5, 5), (1, 1)),
        (3, 13, (5, 5), (1, 1)),
    ]
    assert all(isinstance(model.layer(n), nn.MaxPool2d) for n in (3, 6, 9))
    assert model.layer(3).kernel_size == 2 and model.layer(3).stride == 2
    assert (model.layer(10).in_features, model.layer(10).out_features) == (13 * 7 * 21, 4)
    assert model.layer(12).out_features == 1
    seen = {}

    def hook(module, inputs, output) -> None:
        seen["out"] = output.shape

    model.layer(7).register_forward_hook(hook)
    out = model(torch.zeros(2, 3, 88, 200))
    assert out.shape == (2,) and seen["out"] == (2, 13, 15, 43)


def test_fig2_semantic_network_parameters():
    model = SteeringCNN(SteeringCNNConfig.semantic())
    assert model.layer(1).in_channels == 13
    assert [model.layer(n).out_channels for n in (1, 4, 7)] == [5, 4, 14]
    assert model.layer(10).out_features == 5
    assert model(torch.zeros(1, 13, 88, 200)).shape == (1,)
    remapped = SteeringCNN(SteeringCNNConfig.semantic(num_classes=7))
    assert remapped(torch.zeros(1, 7, 88, 200)).shape == (1,)


def test_one_hot_is_the_class_map_as_channels_last_floats():
    ids = torch.randint(0, 13, (2, 6, 9))
    x = one_hot(ids, 13)
    assert x.shape == (2, 13, 6, 9) and x.dtype == torch.float32
    assert x.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(x, torch.nn.functional.one_hot(ids, 13).permute(0, 3, 1, 2).float())


def test_perception_has_no_skips_everything_goes_through_the_latent():
    model = PerceptionNet(PerceptionConfig(num_classes=7, latent_dim=32)).eval()
    rgb = torch.rand(2, 3, 88, 200)
    latent, logits = model(rgb)
    assert latent.shape == (2, 32) and logits.shape == (2, 7, 88, 200)
    assert torch.allclose(logits, model.decode(model.encode(rgb)))
    # two different images given the same latent decode identically: the forward pass of
    # `other`, its latent replaced by rgb's, gives rgb's logits (a skip would carry other's)
    other = torch.rand(2, 3, 88, 200)
    assert not torch.allclose(model.encode(other), latent)
    same_latent = model.to_latent.register_forward_hook(lambda module, args, out: latent)
    try:
        replaced_latent, other_logits = model(other)
    finally:
        same_latent.remove()
    assert torch.equal(replaced_latent, latent)
    assert torch.allclose(other_logits, logits)
    assert not torch.allclose(model(other)[1], logits)


def test_control_maps_latent_to_steer():
    model = ControlNet(ControlConfig(latent_dim=32))
    assert model(torch.zeros(5, 32)).shape == (5,)


def test_a_command_conditioned_model_steers_by_its_command():
    import pytest

    torch.manual_seed(0)  # its random start must not depend on the tests run before it
    control = ControlNet(ControlConfig(latent_dim=8, commands=4)).eval()
    latent = torch.randn(4, 8)
    branch = torch.tensor([0, 1, 2, 3])
    steer = control(latent.repeat(1, 1), branch)
    assert steer.shape == (4,)
    same_latent = control(latent[:1].repeat(4, 1), branch)
    assert len(set(same_latent.tolist())) == 4  # the command alone changes the steer
    with pytest.raises(ValueError, match="conditioned on the command"):
        control(latent)
    control.train()
    control(latent[:2], torch.tensor([2, 0])).sum().backward()
    head_moved = [sum(p.grad.abs().sum() for p in head.parameters() if p.grad is not None)
                  for head in control.heads]  # fmt: skip
    assert head_moved[0] > 0 and head_moved[2] > 0 and head_moved[1] == 0 == head_moved[3]
    cnn = SteeringCNN(SteeringCNNConfig.semantic(13, commands=4)).eval()
    x = torch.rand(1, 13, 88, 200).repeat(4, 1, 1, 1)
    assert len(set(cnn(x, branch).tolist())) == 4
    one_head = SteeringCNN(cnn.config.__class__.semantic(13))
    assert cnn.layer(10).out_features == 4 * one_head.layer(10).out_features  # a head each
    # a row runs through its command's head alone: the other heads get no gradient
    cnn.train()
    cnn(x[:2], torch.tensor([1, 3])).sum().backward()
    moved = cnn.layer(12).weight.grad.abs().sum(1)
    assert moved[1] > 0 and moved[3] > 0 and moved[0] == 0 and moved[2] == 0
    with pytest.raises(ValueError, match="conditioned on the command"):
        cnn(x)
    assert SteeringCNN(SteeringCNNConfig.semantic(13))(x).shape == (4,)  # Fig. 2 as it is
