"""Code every service shares: labels and remapping, topics, the wire codec (`wire`), the
messages, camera and paint, the collect spec, settings, bus, datasets and importers. Imports
no other package of services."""
