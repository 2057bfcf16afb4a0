"""Runs and watches slr's processes: the process table, the launcher behind `slr up`, the tap,
the soak and the outside half of health (`slr health`). May import the shells' layers below it
(models, simulator, runtime) and core, never a shell itself; driving, studies, analysis and the
CLI import it."""
