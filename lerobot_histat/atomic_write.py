"""Writing a file so that a reader, a crash or a ``kill -9`` sees the old file or the new one, never half."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path


def replace_atomically(path: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` a temporary file beside ``path``, fsync it, then rename it over ``path``.

    The temporary file is named after ``path``, this process and this thread (two writers never share one,
    threads of one process included: ``lerobot-histat-suite --parallel``) and is created by ``write``
    itself, so it gets the usual umask mode (``mkstemp``'s 0600 would replace it).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomically(path: Path, text: str) -> None:
    replace_atomically(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
