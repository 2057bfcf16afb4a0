"""Router service shell: open a router-mode session on SLR_ZENOH_LISTEN and hold it."""

from __future__ import annotations

from services.runtime.service import run_service

SERVICE = "router"


def main() -> None:
    with run_service(SERVICE, mode="router") as service:
        bus = service.connect()
        service.ready()
        service.log.info(
            "router %s listening on %s", bus.session.zid(), ", ".join(service.settings.zenoh_listen)
        )
        while not service.stop.wait(0.5):
            pass
        service.log.info("router stopping")


if __name__ == "__main__":
    main()
