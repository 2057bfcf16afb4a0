"""Perception service: frames in, latent vectors (and reconstructed maps) out."""
