"""What a service process runs on: `process` (logging, signals, malloc, the spawn context, the
worker server that pools fork their workers from, and `end_processes` for child processes;
imports no transport), `service` (settings, logger, stop event, bus, liveliness), `health` (the
beacon behind a container's healthcheck), `status` (the status queryable) and `stage` (the loop
between the bus and a model, for perception and control). May import only core."""
