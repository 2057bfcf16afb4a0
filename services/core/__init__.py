"""Code every service shares: labels and remapping, topics, wire schemas, settings, bus."""
