"""API keys: a dependency of the protected routers, declared to OpenAPI as two security schemes (HTTP
bearer and the `X-API-Key` header), so that the /docs "Authorize" button sends a key.

With no key configured (`app.state.api_keys` empty) every request passes. Public, because they hold no
data: /healthz, /readyz, the page and its static files, and the API docs (/docs, /openapi.json).
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.problems import Problem

bearer = HTTPBearer(
    auto_error=False, scheme_name="BearerKey", description="an API key as 'Authorization: Bearer KEY'"
)
key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    scheme_name="APIKeyHeader",
    description="an API key as 'X-API-Key: KEY'",
)


async def require_api_key(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    header_key: Annotated[str | None, Depends(key_header)],
) -> None:
    """Pass a request that carries a configured key (X-API-Key first, else the Bearer token); 401 without
    a key, 403 for a wrong one."""
    keys: tuple[str, ...] = request.app.state.api_keys
    if not keys:
        return
    given = header_key or (credentials.credentials if credentials else "")
    if not given:
        raise Problem(
            401,
            "Unauthorized",
            "send an API key as 'Authorization: Bearer KEY' or 'X-API-Key: KEY'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    matches = [hmac.compare_digest(given.encode(), key.encode()) for key in keys]  # no early exit
    if not any(matches):
        raise Problem(403, "Forbidden", "the API key is not valid")


API_KEY_REQUIRED = Depends(require_api_key)  # in a router's or a route's `dependencies`


async def caller_identity(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    header_key: Annotated[str | None, Depends(key_header)],
) -> str | None:
    """Who is calling, for resources bound to their creator (live tracks): a SHA-256 of the API key the
    request carries (checked by `require_api_key`), or None when keys are off."""
    if not request.app.state.api_keys:
        return None
    given = header_key or (credentials.credentials if credentials else "")
    return hashlib.sha256(given.encode()).hexdigest()


CallerDep = Annotated[str | None, Depends(caller_identity)]
