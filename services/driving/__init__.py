"""Drives models in the simulator: the closed-loop runner and its route spec, `slr drive`, the
benchmark and DAgger. May import models, simulator, runtime and core; studies and everything
above import it, never the other way."""
