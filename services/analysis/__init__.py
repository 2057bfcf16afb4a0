"""The analysis service: HTTP (app, routes, deps, jobs, store, security, live feed, dashboard)
over the study library. May import studies and every layer below it; only the CLI imports
it."""
