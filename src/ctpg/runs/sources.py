"""The user's source files: those outside ctpg and the installed libraries.

A run's fingerprint hashes them (:func:`ctpg.runs.recorder.source_files`), and an error raised
inside a user's factory is reported at the user's line (:func:`user_line`).
"""

from __future__ import annotations

import sysconfig
import traceback
from pathlib import Path

_OWN = Path(__file__).resolve().parents[1]  # the ctpg package
_LIBRARIES = {Path(sysconfig.get_paths()[k]).resolve() for k in ("stdlib", "purelib", "platlib")}


def is_user_file(path: str | Path) -> bool:
    """Whether ``path`` is a file of the user's, not ctpg's or an installed library's."""
    p = Path(path).resolve()
    return p.is_file() and not any(p.is_relative_to(d) for d in (_OWN, *_LIBRARIES))


def user_line(exc: BaseException) -> str | None:
    """``FILE:LINE`` of the innermost frame of ``exc``'s traceback in a user's file, if any."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if is_user_file(f.filename)]
    return f"{frames[-1].filename}:{frames[-1].lineno}" if frames else None
