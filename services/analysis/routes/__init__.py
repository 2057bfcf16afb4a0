"""REST routes, one module per resource; what they share comes from `services.analysis.deps`."""
