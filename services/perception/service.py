"""Perception service shell: frames in, latents (and reconstructed maps) out."""

from services.core.topics import FRAME, LATENT
from services.models.pipeline import PerceptionRuntime
from services.runtime.stage import serve


def main() -> None:
    serve(
        "perception",
        lambda store, s: PerceptionRuntime(store, s.remapping, s.perception_reconstruct),
        FRAME,
        LATENT,
    )
