"""The `slr` command line: the typer app, assembled from the command groups in the order
`slr --help` lists them. The CLI is the top layer: it may import every other package, and
none imports it. Its modules: common (consoles, failing, settings, a tool's bus session),
progress (the bar), render (one renderer per result kind), and one module per group: stack,
data, train, drive, studies, models."""

from __future__ import annotations

import typer

from services.cli import data, drive, models, stack, studies, train
from services.runtime.process import interrupt_on_signals, keep_freed_memory

app = typer.Typer(
    help="slr: which semantic labels does a driving policy need? (Zenoh pipeline + studies)",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def every_command() -> None:
    # a command that trains or evaluates in this process reuses its freed buffers, as the
    # analysis service's jobs and the training workers do
    keep_freed_memory()
    interrupt_on_signals()  # commands that run services install their own handlers


app.command()(stack.up)
app.command()(stack.health)
app.command()(stack.certs)
app.command()(stack.tap)
app.command()(stack.soak)
app.command()(data.simulate)
app.command("record")(data.record_command)
app.command("import")(data.import_command)
app.command()(studies.fidelity)
app.command("train")(train.train_command)
app.command()(drive.drive)
app.command()(drive.benchmark)
app.command()(stack.remap)
app.command()(studies.study)
app.command()(studies.compare)
app.command()(studies.search)
app.command("reproduce")(studies.reproduce_command)
app.add_typer(models.models_app, name="models")


def main() -> None:
    app()
