"""Perception service shell: frames in, latents (and reconstructed maps) out."""

from services.core.topics import FRAME, LATENT
from services.models.checkpoint import CheckpointError
from services.models.pipeline import PerceptionRuntime
from services.models.store import ModelStore
from services.runtime.stage import serve


def main() -> None:
    serve(
        "perception",
        lambda s: PerceptionRuntime(
            ModelStore.default(s.data_dir, s.shipped_models), s.remapping, s.perception_reconstruct
        ),
        FRAME,
        LATENT,
        unavailable=(CheckpointError,),
    )
