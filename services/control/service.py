"""Control service shell: latents in, steering out."""

from services.core.topics import LATENT, STEERING
from services.models.pipeline import ControlRuntime
from services.runtime.stage import serve


def main() -> None:
    serve("control", lambda store, s: ControlRuntime(store, s.remapping), LATENT, STEERING)
