"""Runs and watches slr's processes: the process table, the launcher behind `slr up`, the tap,
the soak and the outside half of health (`slr health`). May import analysis (its health probe),
the layers below it and core; nothing below imports it."""
