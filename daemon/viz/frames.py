"""The pipe between the daemon and its logging process: length-prefixed msgpack frames."""

from __future__ import annotations

import struct



FRAME = struct.Struct(">I")
MAX_FRAME = 1 << 30

