"""The embedded driving simulator: CARLA's towns, rendering, weather, the ego and its expert,
and its service shell. May import runtime and core; knows nothing of the models."""
