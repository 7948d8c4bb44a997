"""Per-session folders of the demo: each browser session writes only into its own folder, which is removed
when the session ends (the tab is closed) and, with everything else, when the server stops."""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path
from typing import Optional, Union

__all__ = ["SessionDirs"]

_SAFE = re.compile(r"^[A-Za-z0-9_-]{1,128}$")


class SessionDirs:
    """``root/<session id>/`` per session; ``root`` is a fresh temporary folder unless given.

    Use as a context manager (or call :meth:`close`) so the whole tree goes away with the server.
    """

    def __init__(self, root: Optional[Union[str, Path]] = None):
        if root is None:
            self.root = Path(tempfile.mkdtemp(prefix="trellis2-demo-"))
        else:
            self.root = Path(root)
            self.root.mkdir(parents=True, exist_ok=True)

    def path(self, session: str) -> Path:
        """The folder of ``session`` (created); a session id that is not a plain token is refused."""
        if not session or not _SAFE.match(session):
            raise ValueError(f"invalid session id {session!r}")
        folder = self.root / session
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def end(self, session: str) -> None:
        """Remove the folder of ``session`` (no error when it was never made)."""
        if session and _SAFE.match(session):
            shutil.rmtree(self.root / session, ignore_errors=True)

    def sessions(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if p.is_dir()) if self.root.is_dir() else []

    def close(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> "SessionDirs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
