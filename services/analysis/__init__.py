"""The analysis service: HTTP (app, routes, deps, jobs, store, security, live feed, dashboard)
over the study library. May import studies and the layers below; only the CLI and the stack
import it."""
