"""The Zenoh router every slr service connects to (eclipse-zenoh in router mode). Imports
runtime and core; run as a process, imported by nothing."""
