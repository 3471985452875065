"""One error hierarchy; each class maps to one wire error code (DESIGN.md, "Errors")."""


class MotiondError(Exception):
    """Base of every error motiond reports to a client."""

    code = "internal"

    def __init__(self, message: str, **details):
        super().__init__(message)
        self.message = message
        self.details = details

    def to_wire(self) -> dict:
        out = {"code": self.code, "message": self.message}
        out.update(self.details)
        return out


class BadRequest(MotiondError):
    """The request is malformed; the message names the field and the problem."""

    code = "bad_request"


class NotFound(MotiondError):
    code = "not_found"


class Unsafe(MotiondError):
    """A plan failed the safety gate; ``details['report']`` holds the CheckReport."""

    code = "unsafe"


class TooLarge(MotiondError):
    code = "too_large"


class Conflict(MotiondError):
    code = "conflict"


class Internal(MotiondError):
    code = "internal"


class PluginError(Exception):
    """A plugin could not be loaded or registered (raised at start-up, never on the wire)."""


class ConfigError(Exception):
    """The configuration (TOML file or CLI flags) is invalid."""


class StartError(Exception):
    """The daemon cannot start (port in use, data directory locked, store damaged): one line for the user."""
