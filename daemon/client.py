"""A small Python client of the protocol (what the CLI and the tests use).

    with Client(["tcp/127.0.0.1:7447"]) as c:
        demo = c.call("demos/add", {"joint_names": ["a"], "t": [0, 1], "positions": [[0], [1]]})
"""

from __future__ import annotations

from . import codec
from .bus import Bus
from .keys import Keys


class RemoteError(Exception):
    """An error reply: ``code`` and ``message`` as sent by the daemon."""

    def __init__(self, payload: dict):
        self.payload = payload
        self.code = payload.get("code", "internal")
        self.message = payload.get("message", "")
        super().__init__(f"{self.code}: {self.message}")


class NoReply(Exception):
    """Nobody answered: no daemon on that endpoint/namespace, or it timed out."""


class Client:
    def __init__(self, connect: list[str], namespace: str = "motiond", timeout: float = 30.0, zenoh_config=None):
        """``zenoh_config``: a json5 file for what a plain client lacks (user/password, TLS certificates)."""
        self.keys = Keys(namespace)
        self.timeout = timeout
        try:
            self.bus = Bus.for_client(connect, zenoh_config)
        except Exception as e:  # noqa: BLE001 - zenoh.ZError; the bus is the only zenoh importer
            raise NoReply(f"cannot reach a daemon at {', '.join(connect)}: {e}") from None

    def call(self, service: str, request: dict | None = None, timeout: float | None = None,
             namespace: str | None = None) -> dict:
        """Call ``service`` of the daemon in this client's namespace (or in ``namespace``: another daemon)."""
        keys = self.keys if namespace is None else Keys(namespace)
        key = keys.service(service) if not service.startswith(keys.ns + "/") else service
        replies = self.bus.get(key, codec.pack(request or {}), timeout=timeout or self.timeout)
        if not replies:
            raise NoReply(f"no motiond answered {key!r} (is the daemon running, and on this namespace?)")
        ok, payload = replies[0]
        try:
            msg = codec.unpack(payload, 1 << 40)
        except Exception:  # noqa: BLE001 - e.g. zenoh's own "Timeout" error text
            raise NoReply(f"{key}: {payload[:200]!r}") from None
        if not ok:
            raise RemoteError(msg)
        return msg

    def raw(self, service: str, payload: bytes, timeout: float | None = None) -> list[tuple[bool, bytes]]:
        return self.bus.get(self.keys.service(service), payload, timeout=timeout or self.timeout)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
