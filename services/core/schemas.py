"""Transitional: the CLI's imports until they name wire, camera, collect_spec and messages."""

from services.core.wire import *  # noqa: F403
from services.core.camera import *  # noqa: F403
from services.core.messages import *  # noqa: F403
from services.core.collect_spec import *  # noqa: F403
