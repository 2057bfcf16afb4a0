"""`slr models`: the model cache every study and comparison trains into."""

from __future__ import annotations

from typing import Annotated

import typer

from services.cli import render
from services.cli.common import console, fail, load_settings

models_app = typer.Typer(help="The model cache: every model a study or comparison trained.")


@models_app.command("ls")
def models_ls() -> None:
    """List the cached models, newest first."""
    from services.models.cache import ModelCache

    console.print(render.cached_models(ModelCache.default(load_settings().data_dir).entries()))


@models_app.command("rm")
def models_rm(
    model_ids: Annotated[list[str], typer.Argument(help="ids from `slr models ls`")],
) -> None:
    """Remove cached models (a later study trains them again)."""
    from services.models.cache import ModelCache
    from services.models.checkpoint import CheckpointError

    cache = ModelCache.default(load_settings().data_dir)
    unknown = []
    for model_id in model_ids:
        try:
            entry = cache.remove(model_id)
            console.print(f"removed {entry.id} ({entry.kind}, {entry.labels}, seed {entry.seed})")
        except CheckpointError as err:
            unknown.append(str(err))
    if unknown:
        raise fail("; ".join(unknown), 2)
