import numpy as np
import pytest
import torch
from captum.attr import LayerAttribution, LayerGradCam

from services.analysis.gradcam import gradcam, heat_per_label
from services.core.labels import CARLA_LABELS
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig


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


def test_heat_per_label_is_mean_heat_and_share():
    semantic = np.zeros((4, 4), np.uint8)
    semantic[:, 2:] = 7  # right half is road
    heat = np.zeros((4, 4))
    heat[:, 3] = 1.0  # all heat on road pixels
    ranked = heat_per_label(heat, semantic)
    assert ranked[0].label == "Roads" and ranked[0].share == pytest.approx(1.0)
    assert ranked[0].mean_heat == pytest.approx(0.5) and ranked[0].pixels == 8
    assert ranked[1].label == "None" and ranked[1].mean_heat == 0.0
    assert {r.label for r in ranked} <= set(CARLA_LABELS.names)


def test_heat_per_label_ranks_by_share_not_by_mean_heat():
    semantic = np.full((10, 10), CARLA_LABELS.by_name("Roads").id, np.uint8)
    semantic[0, 0] = CARLA_LABELS.by_name("Fences").id  # one hot pixel of a rare label
    heat = np.full((10, 10), 0.1)
    heat[0, 0] = 1.0
    ranked = heat_per_label(heat, semantic)
    assert [r.label for r in ranked] == ["Roads", "Fences"]
    roads, fences = ranked
    assert fences.mean_heat > roads.mean_heat  # the old ranking would have put Fences first
    assert fences.share == pytest.approx(1.0 / 10.9) and fences.pixels == 1
    assert roads.share + fences.share == pytest.approx(1.0)
