"""What C and C++ libraries print: captured, so the command keeps its one-line promise.

urdfdom (through Pinocchio), GTSAM and OpenCV write their own diagnostics straight to file
descriptor 2 (``Error: Error=XML_ERROR_PARSING_TEXT ... at line 103 in model.cpp``),
below Python's ``sys.stderr``. :func:`captured_stderr` points descriptor 2 at a temporary
file while a call runs; the caller folds what was said into its error
(:meth:`Captured.said`) or drops it when the call succeeded. Only the native calls are
wrapped (a URDF parse, an image decode): Python's own warnings stay on stderr.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from typing import IO

#: The longest excerpt of a library's output folded into a message [characters].
MAX_SAID = 240
#: The most of a library's output kept [bytes].
MAX_KEPT = 64 * 1024

# Descriptor 2 is one per process: two threads must not swap it at once.
_LOCK = threading.RLock()


class Captured:
    """What is written on descriptor 2 while the capture runs (readable at any time)."""

    def __init__(self, sink: IO[bytes]) -> None:
        self._sink = sink
        self.text = ""

    def read(self) -> str:
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        if not self._sink.closed:
            self.text = os.pread(self._sink.fileno(), MAX_KEPT, 0).decode("utf-8", "replace")
        return self.text

    def said(self) -> str:
        """``"; the library said: ..."`` on one line (cut), or ``""`` if it said nothing."""
        words = " ".join(self.read().split())
        if not words:
            return ""
        if len(words) > MAX_SAID:
            words = words[: MAX_SAID - 3] + "..."
        return f"; the library said: {words}"


@contextlib.contextmanager
def captured_stderr() -> Iterator[Captured]:
    """Capture file descriptor 2 (C/C++ output included) while the block runs."""
    with _LOCK, tempfile.TemporaryFile() as sink:
        captured = Captured(sink)
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            captured.read()
            os.dup2(saved, 2)
            os.close(saved)
