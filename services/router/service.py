"""Router service shell: open a router-mode session on SLR_ZENOH_LISTEN and hold it."""

from __future__ import annotations

from services.core.bus import Bus, open_session
from services.core.runtime import configure_logging, shutdown_event
from services.core.settings import Settings

SERVICE = "router"


def main() -> None:
    settings = Settings()
    log = configure_logging(settings, SERVICE)
    stop = shutdown_event()
    with open_session(settings, mode="router") as session:
        bus = Bus(session, settings, SERVICE, mode="router")
        bus.declare_alive()
        log.info("router %s listening on %s", session.zid(), ", ".join(settings.zenoh_listen))
        while not stop.wait(0.5):
            pass
        log.info("router stopping")
        bus.close()


if __name__ == "__main__":
    main()
