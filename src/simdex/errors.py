"""Error classes. Messages name the file (or dataset, episode, field) and the problem."""

from __future__ import annotations


class SimdexError(ValueError):
    """Base class of every error simdex raises on bad input or bad use."""


class InputError(SimdexError):
    """One input (an episode file, a dataset column) is unusable; the job reports and skips it."""

    def __init__(self, path: str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = reason

    def __reduce__(self):
        # rebuild from (path, reason) in another process (worker pools, Ray)
        return (type(self), (self.path, self.reason))


class StoreError(SimdexError):
    """A store directory is missing, incomplete, or of another format version."""
