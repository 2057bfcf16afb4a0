"""The embedded driving simulator: CARLA's towns, rendering, weather, the ego and its expert."""
