"""The Zenoh router every slr service connects to (eclipse-zenoh in router mode)."""
