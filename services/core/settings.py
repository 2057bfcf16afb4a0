"""The one settings class. Every value comes from an `SLR_*` environment variable (or `.env`)."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import urlsplit

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from services.core.camera import CAMERA_KINDS, DEFAULT_PAINT, PAINT_PROFILES
from services.core.topics import CHUNK

Endpoints = Annotated[list[str], NoDecode]
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
SECURITY_ENV = tuple(  # the variables of the secure profile
    f"SLR_{name.upper()}"
    for name in (
        "zenoh_tls_root_ca",
        "zenoh_tls_cert",
        "zenoh_tls_key",
        "zenoh_user",
        "zenoh_password",
        "zenoh_password_file",
        "zenoh_users_file",
        "zenoh_access_control",
        "api_token",  # the set's token is the secure stack's
        "api_token_file",
    )
)
SECURITY_FILES = (
    "zenoh_tls_root_ca",
    "zenoh_tls_cert",
    "zenoh_tls_key",
    "zenoh_password_file",
    "zenoh_users_file",
    "api_token_file",
)


def default_instance() -> str:
    host = "".join(c if CHUNK.match(c) else "-" for c in socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SLR_", env_file=".env", extra="ignore")

    zenoh_mode: Literal["client", "peer", "router"] = "client"
    zenoh_connect: Endpoints = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    zenoh_listen: Endpoints = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    zenoh_connect_timeout_ms: int = -1  # -1: a client waits for the router instead of failing
    zenoh_multicast_scouting: bool = False  # off: cross-talk, and it does not cross Docker nets
    # the secure bus profile (README "Running the bus securely"; `slr certs DIR` makes the files)
    zenoh_tls_root_ca: Path | None = None  # a client verifies the router's certificate with it
    zenoh_tls_cert: Path | None = None  # the router's certificate and key: it listens on tls/
    zenoh_tls_key: Path | None = None
    zenoh_user: str | None = None  # user/password authentication with the router
    zenoh_password: SecretStr | None = None
    zenoh_password_file: Path | None = None  # or the password as a file's one line
    zenoh_users_file: Path | None = None  # the router: `user:password` lines it admits
    zenoh_access_control: bool = False  # the router: each user only to its own keys
    namespace: str = "slr"
    instance: str = Field(default_factory=default_instance)
    sim_id: str = "sim0"
    data_dir: Path = Path("~/.local/share/slr")
    api_host: str = "127.0.0.1"
    api_port: int = Field(default=8000, ge=1, le=65535)
    # analysis API hardening (services/analysis/security.py): with a token, every POST, PUT,
    # PATCH and DELETE needs `Authorization: Bearer <token>`; without one the API serves only
    # loopback unless api_insecure says so
    api_token: SecretStr | None = Field(default=None, exclude=True)  # never in a dump
    api_token_file: Path | None = None  # or the token as a file's one line (`slr certs` writes one)
    api_insecure: bool = False
    # where the API is reachable when that is not api_host: a container binds 0.0.0.0 inside
    # and its port is published on this address (compose: SLR_BIND); the bind rule judges it
    api_published_host: str | None = None
    api_max_body_bytes: int = Field(default=1 << 20, ge=1024, le=1 << 30)
    # origins a browser page may call the API from; empty: no CORS headers at all
    api_cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    # jobs run one at a time by default (training takes every core); later ones wait queued
    api_max_running_jobs: int = Field(default=1, ge=1, le=64)
    # a Ray cluster's HOST:PORT: missing models train there (None: on this machine's cores)
    cluster: str | None = None
    dashboard_hz: float = Field(default=10.0, gt=0.0, le=60.0)  # live events per second, at most
    live_depth: int = Field(default=2, ge=1, le=1024)  # samples a latest-only stream keeps
    # simulator service
    sim_town: str = "Town01"
    sim_weathers: str = "1"  # ids or names, comma-separated; cycled per episode
    sim_seed: int = 0
    sim_size: str = "200x88"  # camera WIDTHxHEIGHT
    sim_camera: Literal[CAMERA_KINDS] = "auto"  # auto: corl2017 at 200x88, else pinhole
    sim_paint: Literal[PAINT_PROFILES] = DEFAULT_PAINT  # road paint profile
    sim_rate_hz: float = Field(default=10.0, ge=0.0)  # 0: as fast as subscribers take frames
    sim_speed_mps: float = Field(default=6.0, gt=0.0)
    sim_closed_loop: bool = False  # drive by received steering, frame N waits for steering N
    sim_steer_timeout_s: float = Field(default=0.5, gt=0.0)  # then the expert takes over
    sim_episode_frames: int = Field(default=600, ge=1)
    sim_driver_wait_s: float = Field(default=30.0, ge=0.0)  # closed loop: wait for slr's pipeline
    # perception and control services
    remapping: str = "paper"  # the label table the live pipeline starts with
    perception_reconstruct: bool = True  # also decode and publish the semantic map
    shipped_models: bool = True  # fall back to the checkpoints shipped with slr
    torch_threads: int = Field(default=1, ge=1)  # per pipeline process: they share the cores
    log_level: str = "INFO"
    # a file each service touches while it is on the bus: the containers' healthcheck
    health_file: Path | None = None

    @field_validator("zenoh_connect", "zenoh_listen", "api_cors_origins", mode="before")
    @classmethod
    def split_list(cls, value: object) -> object:
        """Accept `tcp/a:1,tcp/b:2` (or `https://a.example,http://localhost:3000`) or a JSON
        list."""
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [e.strip() for e in text.split(",") if e.strip()]
        return value

    @field_validator("zenoh_connect", "zenoh_listen")
    @classmethod
    def check_endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            proto, sep, address = endpoint.partition("/")
            if not sep or not proto or not address:
                raise ValueError(f"endpoint {endpoint!r} is not of the form proto/host:port")
        return value

    @field_validator("api_token", mode="before")
    @classmethod
    def check_token(cls, value: object) -> object:
        """An empty token (compose passes `${SLR_API_TOKEN:-}`) is no token; a set one must be
        hard to guess and fit in a header."""
        raw = value.get_secret_value() if isinstance(value, SecretStr) else value
        if raw is None or (isinstance(raw, str) and not raw.strip()):
            return None
        header_safe = isinstance(raw, str) and raw.isascii() and raw.isprintable()
        if not header_safe or len(raw) < 16 or " " in raw:
            raise ValueError(
                "SLR_API_TOKEN must be at least 16 printable ASCII characters without spaces, "
                "e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))'"
            )
        return raw

    @field_validator("api_cors_origins")
    @classmethod
    def check_origins(cls, value: list[str]) -> list[str]:
        for origin in value:
            parts = urlsplit(origin)
            if origin != "*" and (
                parts.scheme not in ("http", "https") or not parts.netloc or parts.path
            ):
                raise ValueError(f"CORS origin {origin!r} is not '*' or scheme://host[:port]")
        return value

    @field_validator("namespace", "sim_id", "instance")
    @classmethod
    def check_chunk(cls, value: str) -> str:
        if not CHUNK.match(value):
            raise ValueError(f"{value!r} must be one key chunk: letters, digits, '_', '-', '.'")
        return value

    @field_validator("data_dir", "health_file")
    @classmethod
    def expand(cls, value: Path | None) -> Path | None:
        return value.expanduser() if value is not None else None

    @field_validator(*SECURITY_FILES)
    @classmethod
    def existing_file(cls, value: Path | None) -> Path | None:
        if value is None:
            return None
        path = value.expanduser()
        if not path.is_file():
            raise ValueError(f"no file at {path}")
        return path

    @model_validator(mode="after")
    def check_security(self) -> Settings:
        if self.zenoh_password is not None and self.zenoh_password_file is not None:
            raise ValueError("set SLR_ZENOH_PASSWORD or SLR_ZENOH_PASSWORD_FILE, not both")
        has_password = self.zenoh_password is not None or self.zenoh_password_file is not None
        if has_password and not self.zenoh_user:
            raise ValueError("a password needs its user: set SLR_ZENOH_USER")
        if self.zenoh_user and not has_password:
            raise ValueError(
                f"user {self.zenoh_user!r} needs a password: set SLR_ZENOH_PASSWORD_FILE "
                "(or SLR_ZENOH_PASSWORD)"
            )
        if (self.zenoh_tls_cert is None) != (self.zenoh_tls_key is None):
            raise ValueError("SLR_ZENOH_TLS_CERT and SLR_ZENOH_TLS_KEY go together")
        if self.zenoh_access_control and self.zenoh_users_file is None:
            raise ValueError(
                "access control tells users apart: SLR_ZENOH_ACCESS_CONTROL needs "
                "SLR_ZENOH_USERS_FILE"
            )
        if self.api_token_file is not None:
            if self.api_token is not None:
                raise ValueError("set SLR_API_TOKEN or SLR_API_TOKEN_FILE, not both")
            token = self.api_token_file.read_text().strip()
            if not token:
                raise ValueError(f"the token file {self.api_token_file} is empty")
            self.api_token = SecretStr(Settings.check_token(token))
        return self

    def zenoh_secret(self) -> str | None:
        """The password to log in with, read from its file when it comes as one."""
        if self.zenoh_password_file is not None:
            from services.core.secure import read_password

            return read_password(self.zenoh_password_file)
        return self.zenoh_password.get_secret_value() if self.zenoh_password else None

    def dump_for_child(self) -> dict:
        """The settings as JSON-able values for another process, the password included (a
        JSON dump masks it)."""
        values = self.model_dump(mode="json")
        if self.zenoh_password is not None:
            values["zenoh_password"] = self.zenoh_password.get_secret_value()
        return values
