"""What keeps the analysis API safe to serve: a bearer token on every request that changes
state, a bound on request bodies, CORS only for configured origins, errors that always
serialise, and the rule that an API open to the network, or on the secure bus, has a token.

`harden(app, settings)` installs it on the app; `check_bind(settings)` is the rule, checked
before the service starts.
"""

from __future__ import annotations

import hmac
import ipaddress
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import iter_route_contexts
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.middleware.body_limit import RequestBodyLimitMiddleware
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from services.analysis.api import Problem
from services.core.settings import Settings

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
SCHEME = "bearer"  # the OpenAPI security scheme's name
UNAUTHORIZED = (
    "this request needs 'Authorization: Bearer <token>', the service's SLR_API_TOKEN or the "
    "line of its SLR_API_TOKEN_FILE (on the secure bus: the api-token of its `slr certs` set)"
)


class InsecureBindError(SystemExit):
    """The API would serve a non-loopback address without a token: the service exits with
    this message (a SystemExit, so it reads as one line, not a traceback)."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name other than localhost, or 0.0.0.0's "" spelling
        return False


def check_bind(settings: Settings) -> None:
    """Refuse an API reachable from other hosts without a token, and one whose service logs in
    to the secure bus (its tables and jobs are then worth a login too), unless
    SLR_API_INSECURE=1. A container's API binds 0.0.0.0 inside it; `api_published_host` is then
    where its port is published, and that is what the rule judges."""
    if settings.api_token is not None or settings.api_insecure:
        return
    if settings.zenoh_user is not None:
        raise InsecureBindError(
            "analysis: refusing to serve the API without a token on the secure bus: any local "
            "user could start jobs and change tables. Set SLR_API_TOKEN_FILE to the set's "
            "api-token (`slr certs DIR` writes DIR/api-token and names it in "
            "DIR/env/analysis.env), or SLR_API_INSECURE=1 to serve it open."
        )
    host = settings.api_published_host or settings.api_host
    if is_loopback(host):
        return
    where = f"{host}:{settings.api_port}"
    loopback = (
        "publish it on 127.0.0.1 (compose: SLR_BIND)"
        if settings.api_published_host
        else "serve on 127.0.0.1 (SLR_API_HOST)"
    )
    raise InsecureBindError(
        f"analysis: refusing to serve the API on {where} without a token: anyone who reaches "
        "it could start jobs and change tables. Set SLR_API_TOKEN (clients then send "
        f"'Authorization: Bearer <token>'), {loopback}, or set SLR_API_INSECURE=1 to serve "
        "it open."
    )


class BearerAuth:
    """401 for a state-changing request without `Authorization: Bearer <token>`; the token is
    compared in constant time. Reads (GET, HEAD) and CORS preflights (OPTIONS) stay open."""

    def __init__(self, app: ASGIApp, token: str):
        self.app = app
        self.token = token.encode()

    def authorized(self, scope: Scope) -> bool:
        for name, value in scope["headers"]:
            if name == b"authorization":
                scheme, _, presented = value.partition(b" ")
                return scheme.lower() == b"bearer" and hmac.compare_digest(
                    presented.strip(), self.token
                )
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        changes_state = scope["type"] == "http" and scope["method"] in STATE_CHANGING
        if changes_state and not self.authorized(scope):
            response = JSONResponse(
                {"detail": UNAUTHORIZED},
                status_code=401,
                headers={"WWW-Authenticate": 'Bearer realm="slr"'},
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


def too_large(limit: int) -> JSONResponse:
    return JSONResponse(
        {"detail": f"the request body is over {limit} bytes (SLR_API_MAX_BODY_BYTES)"},
        status_code=413,
    )


class DeclaredLengthLimit:
    """413 at once for a body whose Content-Length is over the limit, before the app reads
    it; Starlette's RequestBodyLimitMiddleware behind this stops a chunked body that grows
    past the limit while it is read."""

    def __init__(self, app: ASGIApp, limit: int):
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            length = Headers(scope=scope).get("content-length", "")
            if length.isdigit() and int(length) > self.limit:
                await too_large(self.limit)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def json_safe(value: Any) -> Any:
    """`value` as plain JSON: numbers JSON cannot carry (inf, nan) and anything else that is
    not JSON become strings."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(v) for v in value]
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return str(value)


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's 422, with the input quoted even when it is `1e309` (inf) or NaN."""
    issues = [{k: v for k, v in issue.items() if k != "url"} for issue in exc.errors()]
    return JSONResponse({"detail": json_safe(issues)}, status_code=422)


async def method_not_allowed(request: Request, exc: HTTPException) -> JSONResponse:
    """405 whose `Allow` lists every method of the path, not only those of the first route
    that matched it (each method of a path is a route of its own)."""
    methods = sorted(
        {
            method
            for route in iter_route_contexts(request.app.routes)
            if route.path_regex.match(request.url.path)
            for method in route.methods or ()
        }
    )
    return JSONResponse(
        {"detail": "Method Not Allowed"}, status_code=405, headers={"Allow": ", ".join(methods)}
    )


def document(app: FastAPI, settings: Settings) -> None:
    """The OpenAPI schema says what the layers answer: 400 to a body that is not text, 413 to
    one past the limit, and with a token, the bearer scheme and 401 on every state-changing
    operation."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        problem = {"$ref": "#/components/schemas/Problem"}
        components = schema.setdefault("components", {})
        components.setdefault("schemas", {})["Problem"] = Problem.model_json_schema()
        if settings.api_token is not None:
            components["securitySchemes"] = {SCHEME: {"type": "http", "scheme": "bearer"}}
        for operations in schema["paths"].values():
            for method, operation in operations.items():
                responses = operation["responses"]
                if "requestBody" in operation:
                    responses["400"] = {
                        "description": "The body is not text JSON can parse (not UTF-8)",
                        "content": {"application/json": {"schema": problem}},
                    }
                    responses["413"] = {
                        "description": f"The body is over {settings.api_max_body_bytes} bytes",
                        "content": {"application/json": {"schema": problem}},
                    }
                if settings.api_token is not None and method.upper() in STATE_CHANGING:
                    operation["security"] = [{SCHEME: []}]
                    responses["401"] = {
                        "description": "No token, or not the service's (SLR_API_TOKEN)",
                        "content": {"application/json": {"schema": problem}},
                    }
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def harden(app: FastAPI, settings: Settings) -> None:
    """Install every layer on `app`: outermost CORS (only with configured origins, so that
    even a 401 carries its headers), then the token check, then the body limits."""
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(405, method_not_allowed)
    limit = settings.api_max_body_bytes
    app.add_exception_handler(413, lambda request, exc: too_large(limit))
    # middleware added last runs first
    app.add_middleware(RequestBodyLimitMiddleware, max_body_size=limit)
    app.add_middleware(DeclaredLengthLimit, limit=limit)
    if settings.api_token is not None:
        app.add_middleware(BearerAuth, token=settings.api_token.get_secret_value())
    if settings.api_cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.api_cors_origins,
            allow_methods=["GET", "POST", "PUT", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    document(app, settings)
