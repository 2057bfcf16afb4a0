"""Test helper service that dies at start, as a service with a broken config would."""

import sys

print("loading model store /nowhere", flush=True)
sys.exit("error: no such model store: /nowhere")
