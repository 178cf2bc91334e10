"""The one exception type for bad input that a caller can answer (never a crash)."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input with an ErrorReply code and the dotted path of the offending field."""

    def __init__(self, code: str, message: str, path: str | None = None):
        super().__init__(f"{path}: {message}" if path else message)
        self.code = code
        self.message = message
        self.path = path
