"""Process plumbing every service shell shares: logging and clean shutdown on signals."""

from __future__ import annotations

import logging
import signal
import sys
import threading

from services.core.settings import Settings


def configure_logging(settings: Settings, service: str) -> logging.Logger:
    logging.basicConfig(
        level=settings.log_level.upper(),
        format=f"%(asctime)s {service} %(levelname)s %(message)s",
        stream=sys.stderr,
        force=True,
    )
    return logging.getLogger(f"services.{service}")


def shutdown_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service leaves its loop and closes its session."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop
