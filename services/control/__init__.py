"""Control service shell: latent vectors in, steering out. Imports models, runtime and core;
run as a process, imported by nothing."""
