"""Control service shell: latents in, steering out."""

from services.core.topics import LATENT, STEERING
from services.models.checkpoint import CheckpointError
from services.models.pipeline import ControlRuntime
from services.models.store import ModelStore
from services.runtime.stage import serve


def main() -> None:
    serve(
        "control",
        lambda s: ControlRuntime(ModelStore.default(s.data_dir, s.shipped_models), s.remapping),
        LATENT,
        STEERING,
        unavailable=(CheckpointError,),
    )
