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


class DiskFullError(SimdexError):
    """A file could not be written: its disk (or the file-size limit) is full. Names the file,
    the bytes it needed and the bytes free."""

    def __init__(self, path: str, needed: int, free: int | None = None, limit: bool = False):
        what = "the file-size limit was reached" if limit else "no space left on device"
        free_s = f", {free:,} free" if free is not None else ""
        fix = "raise the limit (ulimit -f)" if limit else "free space"
        self.strerror = f"{what} writing {path}: {needed:,} bytes needed{free_s}"
        super().__init__(f"{self.strerror} (stopped; {fix} and run the same command again)")
        self.path, self.needed, self.free, self.limit = str(path), needed, free, limit

    def __reduce__(self):
        # rebuild in another process (worker pools, Ray)
        return (type(self), (self.path, self.needed, self.free, self.limit))


def check_int(name: str, value, minimum: int = 1, none_ok: bool = False) -> None:
    """Raise :class:`SimdexError` naming ``name`` and ``value`` unless it is an integer
    ``>= minimum`` (or None, when ``none_ok``)."""
    import numbers

    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise SimdexError(f"{name} = {value!r}: must be {what}" + (" or None" if none_ok else ""))


def check_number(name: str, value, minimum: float | None = None,
                 maximum: float | None = None) -> None:
    """Raise :class:`SimdexError` unless ``value`` is a finite number within the bounds."""
    import math
    import numbers

    ok = (not isinstance(value, bool) and isinstance(value, numbers.Real)
          and math.isfinite(value) and (minimum is None or value >= minimum)
          and (maximum is None or value <= maximum))
    if not ok:
        rng = (f" in [{minimum:g}, {maximum:g}]" if minimum is not None and maximum is not None
               else f" >= {minimum:g}" if minimum is not None
               else f" <= {maximum:g}" if maximum is not None else "")
        raise SimdexError(f"{name} = {value!r}: must be a finite number{rng}")
