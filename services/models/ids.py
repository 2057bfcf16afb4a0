"""A cached model's id: the hash of what determined its weights, in hex. Apart from the cache,
so that the REST API checks an id without importing torch."""

from __future__ import annotations

import hashlib
import re

DIGEST_BYTES = 10
MODEL_ID_PATTERN = re.compile(rf"^[0-9a-f]{{{2 * DIGEST_BYTES}}}$")


def model_id_of(key: str) -> str:
    return hashlib.blake2b(key.encode(), digest_size=DIGEST_BYTES).hexdigest()
