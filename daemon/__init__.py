"""motiond — demonstrations in, safe robot motion out, over Eclipse Zenoh."""

from .hookspecs import hookimpl

__version__ = "0.1.0"
PROTOCOL = 1

__all__ = ["hookimpl", "__version__", "PROTOCOL"]
