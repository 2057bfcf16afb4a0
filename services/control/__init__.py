"""Control service: latent vectors in, steering out."""
