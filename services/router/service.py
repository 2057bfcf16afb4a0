"""Router service shell: open a router-mode session on SLR_ZENOH_LISTEN and hold it."""

from __future__ import annotations

from services.runtime.service import run_service

SERVICE = "router"


def main() -> None:
    with run_service(SERVICE, mode="router") as service:
        bus = service.connect()
        service.ready()
        settings = service.settings
        guards = [
            name
            for name, on in (
                ("TLS", settings.zenoh_tls_cert is not None),
                ("user/password", settings.zenoh_users_file is not None),
                ("access control", settings.zenoh_access_control),
            )
            if on
        ]
        service.log.info(
            "router %s listening on %s%s",
            bus.session.zid(),
            ", ".join(settings.zenoh_listen),
            f" ({', '.join(guards)})" if guards else "",
        )
        while not service.stop.wait(0.5):
            pass
        service.log.info("router stopping")


if __name__ == "__main__":
    main()
