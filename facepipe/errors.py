"""Error types. Every message names the file, the item and what is wrong."""

from __future__ import annotations

from pathlib import Path


class FacepipeError(Exception):
    """Base class for errors the user can act on (printed without a traceback)."""


class InputError(FacepipeError):
    """Bad input data: ``InputError(path, what, item=None)``.

    Formats as ``"<path>: <item>: <what>"`` (item omitted when None).
    """

    def __init__(self, path: str | Path | None, what: str, item: str | None = None):
        self.path = None if path is None else Path(path)
        self.item = item
        self.what = what
        parts = [str(p) for p in (self.path, item) if p is not None]
        super().__init__(": ".join(parts + [what]))


class ConfigError(FacepipeError):
    """Bad pipeline or stage configuration: names the file and the key."""

    def __init__(self, path: str | Path, key: str | None, what: str):
        self.path = Path(path)
        self.key = key
        where = f"{path}" + (f": [{key}]" if key else "")
        super().__init__(f"{where}: {what}")


class NoOpenCLError(FacepipeError):
    """No usable OpenCL platform or device."""


class RunStopped(FacepipeError):
    """The run cannot go on (disk full, build directory not writable, scheduler gone).

    Completed items are kept; the message says what to fix before rerunning.
    """


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds like Ctrl-C (exit status 143)."""
