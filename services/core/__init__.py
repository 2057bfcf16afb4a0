"""Code every service shares: labels and remapping, topics, the wire codec (`wire`), the
messages, camera and paint, the collect spec, settings, bus, datasets and importers, and
the `Progress` long work reports. Imports no other package of services."""
