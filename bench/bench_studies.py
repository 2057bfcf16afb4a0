"""Studies against Captum: label removal vs FeatureAblation (with the best batching Captum
allows: every channel's perturbation in one forward pass) and Grad-CAM vs LayerGradCam, on the
same model and data. Goal: identical numbers (within float32 rounding, 1e-6), at least 2x
faster."""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from captum.attr import FeatureAblation, LayerAttribution, LayerGradCam

from bench.harness import Verdict, table, verdict
from services.models.one_hot_conv import one_hot
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.models.train import rgb_tensor
from services.studies.gradcam import gradcam_targets
from services.studies.label_removal import label_removal

FRAMES = 128
# medians of pairs timed in alternation: a short call is at the mercy of the shared machine
REMOVAL_REPEATS = 3
GRADCAM_REPEATS = 11
SAME_NUMBERS = 1e-6  # the most two results may differ by and still be the same numbers


def timed_pair(ours, theirs, repeats: int) -> tuple[float, object, float, object]:
    """Median seconds and last output of each, timed in alternation after one warm-up call
    each, so that the machine's drift hits both sides alike."""
    ours(), theirs()
    ours_times, theirs_times, ours_out, theirs_out = [], [], None, None
    for _ in range(repeats):
        start = time.perf_counter()
        ours_out = ours()
        ours_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        theirs_out = theirs()
        theirs_times.append(time.perf_counter() - start)
    return (
        statistics.median(ours_times),
        ours_out,
        statistics.median(theirs_times),
        theirs_out,
    )


def run() -> list[Verdict]:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    semantic = rng.integers(0, 13, (FRAMES, 88, 200)).astype(np.uint8)
    steer = rng.uniform(-0.5, 0.5, FRAMES).astype(np.float32)
    semantic_model = SteeringCNN(SteeringCNNConfig.semantic()).eval()
    x = one_hot(torch.from_numpy(semantic.astype(np.int64)), 13)
    t = torch.from_numpy(steer)
    mask = torch.arange(13).view(1, 13, 1, 1).expand(1, 13, 88, 200)

    def captum_removal():
        def squared_error(inputs):  # captum stacks perturbations along the batch
            return (semantic_model(inputs) - t.repeat(len(inputs) // len(t))) ** 2

        with torch.no_grad():
            return FeatureAblation(squared_error).attribute(
                x, baselines=0.0, feature_mask=mask, perturbations_per_eval=13
            )

    ours_s, ours, theirs_s, attribution = timed_pair(
        lambda: label_removal(semantic_model, semantic, steer, batch_size=16),
        captum_removal,
        REMOVAL_REPEATS,
    )
    ours_by = {r.label: r.increase for r in ours.labels}
    from services.core.labels import CARLA_LABELS

    removal_diff = max(
        abs(ours_by[CARLA_LABELS[c].name] + float(attribution[:, c, 0, 0].mean()))
        for c in range(13)
    )

    rgb_model = SteeringCNN(SteeringCNNConfig.rgb()).eval()
    # built as the study builds its batch (channels_last in memory, like every RGB tensor slr
    # makes), for both implementations alike
    images = rgb_tensor(rng.integers(0, 256, (FRAMES, 88, 200, 3), dtype=np.uint8), "cpu")
    # the study needs both targets (signed steer and its magnitude): ours share one forward and
    # backward pass; Captum needs one attribute call per target

    def captum_gradcam():
        maps = {}
        for target, forward in (("signed", rgb_model), ("magnitude", lambda x: rgb_model(x).abs())):
            attr = LayerGradCam(forward, rgb_model.layer(7)).attribute(
                images, relu_attributions=True
            )
            maps[target] = LayerAttribution.interpolate(attr, (88, 200), "bilinear")[:, 0]
        return maps

    ours_g_s, heat, theirs_g_s, heat_captum = timed_pair(
        lambda: gradcam_targets(rgb_model, rgb_model.layer(7), images),
        captum_gradcam,
        GRADCAM_REPEATS,
    )
    gradcam_diff = max(
        float((heat[t] - heat_captum[t].detach()).abs().max()) for t in ("signed", "magnitude")
    )
    table(
        f"studies on {FRAMES} frames at 200x88 (medians of {REMOVAL_REPEATS} and "
        f"{GRADCAM_REPEATS} alternating pairs)",
        ["study", "slr s", "Captum s", "speed-up", "max |difference|"],
        [
            ["label removal (13 labels)", ours_s, theirs_s, theirs_s / ours_s, removal_diff],
            [
                "Grad-CAM layer 7, both targets",
                ours_g_s,
                theirs_g_s,
                theirs_g_s / ours_g_s,
                gradcam_diff,
            ],
        ],
    )
    # the same numbers: float32 sums in another order differ in the last digits, nothing more
    return [
        verdict(
            "label removal, max |difference| from Captum FeatureAblation",
            removal_diff,
            SAME_NUMBERS,
            higher_is_better=False,
        ),
        verdict("label removal speed-up over Captum FeatureAblation", theirs_s / ours_s, 2.0),
        verdict(
            "Grad-CAM, max |difference| from Captum LayerGradCam",
            gradcam_diff,
            SAME_NUMBERS,
            higher_is_better=False,
        ),
        verdict("Grad-CAM speed-up over Captum LayerGradCam", theirs_g_s / ours_g_s, 2.0),
    ]
