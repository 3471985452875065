"""Example motiond plugins, one of each kind (see docs/plugins.md): install with ``pip install ./examples``."""
