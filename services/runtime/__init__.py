"""What a service process runs on: `process` (logging, signals, malloc; imports no transport),
`service` (settings, logger, stop event, bus, liveliness and health beacon) and `stage` (the
loop between the bus and a model, for perception and control)."""
