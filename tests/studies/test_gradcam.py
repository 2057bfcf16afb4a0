import numpy as np
import pytest
import torch
from captum.attr import LayerAttribution, LayerGradCam

from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.studies.gradcam import (
    empty_maps,
    gradcam,
    label_heat_mass,
    randomised_copy,
    rank_correlation,
    signed_parts,
)


@pytest.mark.parametrize("target", ["signed", "magnitude"])
def test_gradcam_equals_captum_layer_gradcam(target):
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.rgb()).eval()
    x = torch.rand(4, 3, 88, 200)
    ours = gradcam(model, model.layer(7), x, target)

    def forward(inputs):
        out = model(inputs)
        return out.abs() if target == "magnitude" else out

    attribution = LayerGradCam(forward, model.layer(7)).attribute(x, relu_attributions=True)
    theirs = LayerAttribution.interpolate(attribution, (88, 200), "bilinear")[:, 0]
    assert ours.shape == (4, 88, 200)
    assert torch.allclose(ours, theirs, atol=1e-5)
    assert (ours >= 0).all()


def test_any_model_through_a_forward_hook():
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.rgb()).eval()
    wrapped = torch.nn.Sequential(model)  # not the Fig. 2 class: the generic path
    x = torch.rand(2, 3, 88, 200)
    assert torch.allclose(
        gradcam(wrapped, model.layer(7), x), gradcam(model, model.layer(7), x), atol=1e-6
    )


def test_signed_parts_equal_captum_for_y_and_minus_y():
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.rgb()).eval()
    x = torch.rand(4, 3, 88, 200)
    ours = signed_parts(model, model.layer(7), x)
    for side, forward in (("right", model), ("left", lambda inputs: -model(inputs))):
        attribution = LayerGradCam(forward, model.layer(7)).attribute(x, relu_attributions=True)
        theirs = LayerAttribution.interpolate(attribution, (88, 200), "bilinear")[:, 0]
        assert ours[side].shape == (4, 88, 200)
        assert torch.allclose(ours[side], theirs, atol=1e-5), side
    # relu(s) - relu(-s) = s and the upsampling is linear: the parts give back the signed map
    signed = gradcam(model, model.layer(7), x, "signed", relu=False)
    assert torch.allclose(ours["right"] - ours["left"], signed, atol=1e-6)


def test_label_heat_mass_equals_a_loop_and_gives_the_shares():
    rng = np.random.default_rng(0)
    heat = rng.random((3, 5, 7))
    semantic = rng.integers(0, 13, (3, 5, 7))
    mass = label_heat_mass(heat, semantic, 13)
    expected = np.array(
        [[heat[n][semantic[n] == label].sum() for label in range(13)] for n in range(3)]
    )
    assert mass.shape == (3, 13)
    assert np.allclose(mass, expected)
    for label in range(13):  # a label's share of the frames' heat, from the mass
        share = heat[semantic == label].sum() / heat.sum()
        assert mass[:, label].sum() / mass.sum() == pytest.approx(share)
    with pytest.raises(ValueError, match=r"label ids must lie in 0\.\.4"):
        label_heat_mass(heat, semantic, 5)  # ids up to 12 do not fit 5 labels


def test_empty_maps_counts_frames_with_no_heat():
    heat = np.zeros((4, 3, 3))
    heat[1, 0, 0] = 0.2
    heat[3] = 1.0
    assert empty_maps(heat) == 2
    assert empty_maps(heat, tolerance=0.5) == 3
    assert empty_maps(np.zeros((0, 3, 3))) == 0


def test_randomised_copy_resets_every_layer_and_leaves_the_original():
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.rgb())
    before = {k: v.clone() for k, v in model.state_dict().items()}
    state = torch.random.get_rng_state()
    copy_a, copy_b = randomised_copy(model, seed=1), randomised_copy(model, seed=1)
    assert torch.equal(torch.random.get_rng_state(), state)  # the global stream is untouched
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key])
        assert not torch.equal(copy_a.state_dict()[key], value), key
        assert torch.equal(copy_a.state_dict()[key], copy_b.state_dict()[key])  # seeded
    other = randomised_copy(model, seed=2).state_dict()
    assert not torch.equal(other["layers.7.weight"], copy_a.state_dict()["layers.7.weight"])


def test_randomised_copy_refuses_a_layer_it_cannot_reset():
    model = torch.nn.Sequential(torch.nn.Linear(2, 2))
    model.register_parameter("scale", torch.nn.Parameter(torch.ones(1)))
    with pytest.raises(ValueError, match="cannot be reset"):
        randomised_copy(model, seed=0)


def test_rank_correlation_is_spearman_per_frame():
    rng = np.random.default_rng(0)
    a = rng.random((2, 4, 5))
    assert rank_correlation(a, a) == pytest.approx(1.0)
    assert rank_correlation(a, -a) == pytest.approx(-1.0)
    assert rank_correlation(a, a**3 + 2) == pytest.approx(1.0)  # monotone: ranks unchanged
    # a constant map has nothing to rank: 0 for that frame, not NaN
    b = a.copy()
    b[1] = 0.0
    assert rank_correlation(a, b) == pytest.approx(0.5)
    # ties take their mean rank: [0, 0, 1, 2] against [0, 1, 2, 3] is Pearson on
    # [1.5, 1.5, 3, 4] and [1, 2, 3, 4]
    x = np.array([0.0, 0.0, 1.0, 2.0]).reshape(1, 2, 2)
    y = np.array([0.0, 1.0, 2.0, 3.0]).reshape(1, 2, 2)
    expected = np.corrcoef([1.5, 1.5, 3, 4], [1, 2, 3, 4])[0, 1]
    assert rank_correlation(x, y) == pytest.approx(expected)
    with pytest.raises(ValueError, match=r"need two \(N, H, W\) stacks"):
        rank_correlation(a, a[:1])
