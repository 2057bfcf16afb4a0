"""Control service shell: load the model pair for SLR_REMAPPING, then run the stage."""

from __future__ import annotations

import sys

from services.core.bus import Bus
from services.core.runtime import configure_logging, shutdown_event
from services.core.settings import Settings
from services.core.topics import LATENT, STEERING
from services.models.checkpoint import CheckpointError
from services.models.pipeline import ControlRuntime
from services.models.stage import run_stage
from services.models.store import ModelStore

SERVICE = "control"


def main() -> None:
    settings = Settings()
    log = configure_logging(settings, SERVICE)
    stop = shutdown_event()
    try:
        runtime = ControlRuntime(
            ModelStore.default(settings.data_dir, settings.shipped_models), settings.remapping
        )
    except CheckpointError as err:
        sys.exit(f"control cannot start: {err}")
    with Bus.connect(settings, SERVICE) as bus:
        run_stage(bus, SERVICE, runtime, LATENT, STEERING, stop, log)
