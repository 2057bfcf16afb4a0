"""Perception service shell: frames in, latent vectors (and reconstructed maps) out. Imports
models, runtime and core; run as a process, imported by nothing."""
