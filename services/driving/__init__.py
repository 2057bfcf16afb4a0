"""Drives models in the simulator: the closed-loop runner and its route spec, `slr drive`, the
benchmark and DAgger. May import stack (a drive over the bus starts the pipeline's processes),
models, simulator, runtime and core; studies and the layers above import it."""
