"""Reading JSON and writing files: the one place that touches the file system for outputs.

- :func:`parse_json` / :func:`load_json`: JSON text or a file to a document, with keys
  given twice remembered (Python's json keeps the last) and one-line errors naming the
  line and column;
- atomic writes (:func:`write_json_atomic`, :func:`write_bytes_atomic`,
  :func:`write_text_atomic`, :func:`write_csv_atomic`): a temporary file in the target's
  folder, fsync, then ``os.replace``, so a reader sees the old file or the new one, never
  half of one (a writer killed mid-way leaves a hidden ``.<name>.<pid>-<id>.tmp``, which
  the next write of that file removes); JSON is written with ``allow_nan=False`` (NaN
  and Infinity are not JSON) and floats by ``repr`` (exact round trip);
- :func:`refuse_overwrite`: an output path that is one of the user's inputs is refused;
  :func:`refuse_existing`: an output file that exists is refused unless ``--force``;
- untrusted inputs (:class:`FilePolicy`, :func:`referenced_file`, :func:`check_size`):
  a file a set refers to must stay inside the set's folder (unless external files are
  allowed), be a regular file and stay under its kind's size limit; every file read is
  held to that limit before it is read.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import io
import json
import math
import os
import stat
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextvars import ContextVar
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from fusion.errors import FileRefused, FusionError, OutputError, SetFormatError, UsageError

__all__ = [
    "DEFAULT_LIMITS",
    "FilePolicy",
    "check_folder",
    "check_size",
    "file_policy",
    "load_json",
    "make_folder",
    "parse_json",
    "parse_size_limit",
    "referenced_file",
    "refuse_existing",
    "refuse_overwrite",
    "same_file",
    "using_file_policy",
    "write_bytes_atomic",
    "write_csv_atomic",
    "write_json_atomic",
    "write_text_atomic",
]


MiB = 1 << 20
#: Size limits per kind of file [bytes] (``--size-limit KIND=MB`` raises them); ``pixels``
#: caps an image's width x height, read from its header before it is decoded.
DEFAULT_LIMITS: dict[str, int] = {
    "json": 256 * MiB,
    "urdf": 32 * MiB,
    "image": 64 * MiB,
    "pixels": 64_000_000,
    "bag": 16 * 1024 * MiB,
    "table": 1024 * MiB,
}


@dataclass(frozen=True)
class FilePolicy:
    """What files an input may make us read.

    Attributes:
        allow_external: a set may refer to files outside its own folder (an absolute
            path, ``..``, a link that leads out); off by default: sets travel between
            sites and people, and a set naming ``/etc/passwd`` as its URDF is refused.
        limits: the size limit of each kind of file (:data:`DEFAULT_LIMITS`).
    """

    allow_external: bool = False
    limits: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_LIMITS))

    def with_limits(self, **limits: int) -> FilePolicy:
        return replace(self, limits={**self.limits, **limits})


_DEFAULT_POLICY = FilePolicy()
_POLICY: ContextVar[FilePolicy | None] = ContextVar("fusion_file_policy", default=None)


def file_policy() -> FilePolicy:
    """The policy in force (the CLI sets it from its options)."""
    return _POLICY.get() or _DEFAULT_POLICY


def set_file_policy(policy: FilePolicy) -> None:
    """Read files under ``policy`` from now on (in this context: the CLI's options)."""
    _POLICY.set(policy)


@contextlib.contextmanager
def using_file_policy(policy: FilePolicy) -> Iterator[FilePolicy]:
    """Read files under ``policy`` inside the ``with`` block."""
    token = _POLICY.set(policy)
    try:
        yield policy
    finally:
        _POLICY.reset(token)


def check_size(path: Path, kind: str, *, file: str | Path | None = None, field: str | None = None):
    """Refuse ``path`` when it is not a regular file or exceeds ``kind``'s size limit.

    Returns the file's size [bytes]. ``file``/``field`` name where the path came from.

    Raises:
        FileRefused: not a regular file (a folder, a device, a pipe) or too large.
    """
    where = {"file": file if file is not None else path, "path": field}
    try:
        info = path.stat()
    except ValueError:  # a NUL byte in the name
        raise FileRefused(
            "not a valid file name", **where, value=str(path), expected="a file"
        ) from None
    except OSError as exc:
        raise FileRefused(
            f"cannot read the file ({exc.strerror})", **where, value=str(path), expected="a file"
        ) from None
    if not stat.S_ISREG(info.st_mode):
        raise FileRefused("not a regular file", **where, value=str(path), expected="a file")
    limit = file_policy().limits[kind]
    if info.st_size > limit:
        raise FileRefused(
            f"{kind} file too large ({_size_text(info.st_size)})",
            **where,
            value=str(path),
            expected=f"at most {_size_text(limit)} (raise it with --size-limit {kind}=MiB)",
        )
    return info.st_size


def parse_size_limit(text: str) -> tuple[str, int]:
    """``KIND=N`` of ``--size-limit`` as ``(kind, limit)``: N in MiB, or in megapixels for
    ``pixels``; the limit as :data:`DEFAULT_LIMITS` holds it (bytes, pixels), at least 1.

    Raises:
        UsageError: an unknown kind, or N not a positive number.
    """
    kind, _, number = text.partition("=")
    try:
        value = float(number)
    except ValueError:
        value = -1.0
    if kind not in DEFAULT_LIMITS or not (math.isfinite(value) and value > 0):
        raise UsageError(
            "bad size limit",
            path="--size-limit",
            value=text,
            expected=f"KIND=N with KIND one of {', '.join(DEFAULT_LIMITS)} and N > 0",
        )
    return kind, max(1, int(value * (1_000_000 if kind == "pixels" else MiB)))


def _size_text(n: int) -> str:
    return f"{n / MiB:.4g} MiB" if n >= MiB else f"{n} bytes"


def referenced_file(
    base_dir: Path, name: str, kind: str, *, file: str | Path | None, field: str
) -> Path:
    """The file a set names (``field`` in ``file``), resolved against the set's folder.

    It must stay inside ``base_dir`` (links followed) unless the policy allows external
    files, be a regular file and respect ``kind``'s size limit.

    Raises:
        FileRefused: it leads out of the set's folder, is not a regular file, or is too
            large; FileNotFoundError is left to the caller (it words "not found").
    """
    path = Path(base_dir) / name
    if not file_policy().allow_external and not _inside(path, Path(base_dir)):
        raise FileRefused(
            "refers to a file outside the set's folder",
            file=file,
            path=field,
            value=name,
            expected="a path inside the set's folder (or --allow-external-files)",
        )
    try:
        exists = path.exists()
    except (OSError, ValueError):
        exists = True  # let check_size name what is wrong with it
    if exists:
        check_size(path, kind, file=file, field=field)
    return path


def _inside(path: Path, folder: Path) -> bool:
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError, ValueError):  # a link loop, a NUL byte: not a file of ours
        return False


class _JSONObject(dict):
    """A parsed JSON object that remembers keys given more than once (json keeps the last)."""

    duplicates: tuple[str, ...] = ()


def _object_from_pairs(pairs: list[tuple[str, Any]]) -> _JSONObject:
    obj = _JSONObject(pairs)
    if len(obj) != len(pairs):
        keys = [key for key, _ in pairs]
        obj.duplicates = tuple(dict.fromkeys(k for i, k in enumerate(keys) if k in keys[:i]))
    return obj


def parse_json(text: str, *, file: str | Path | None = None) -> Any:
    """A JSON document from text, remembering duplicate keys for validation.

    Raises:
        SetFormatError: the text is not JSON.
    """
    try:
        return json.loads(text, object_pairs_hook=_object_from_pairs)
    except json.JSONDecodeError as exc:
        # A one-line text (a stream's line) is placed by its caller; a file by line here.
        where = (
            f"line {exc.lineno}, column {exc.colno}"
            if "\n" in text.strip() or file
            else f"column {exc.colno}"
        )
        problem = f"malformed JSON at {where}: {exc.msg}"
        raise SetFormatError(problem, file=file, show_value=False, expected="valid JSON") from None
    except (ValueError, RecursionError) as exc:
        raise SetFormatError(
            f"malformed JSON ({exc})", file=file, show_value=False, expected="valid JSON"
        ) from None


def load_json(path: Path) -> Any:
    """The JSON document in ``path``; the file is only read, never modified (and
    refused beyond the policy's ``json`` size limit, or when it is not a regular file)."""
    check_size(path, "json")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise FusionError(
            f"cannot read the file ({exc.strerror})",
            file=path,
            show_value=False,
            expected="a readable JSON file",
        ) from None
    except UnicodeDecodeError as exc:
        raise SetFormatError(
            f"not UTF-8 text (bad byte at offset {exc.start})",
            file=path,
            show_value=False,
            expected="a UTF-8 encoded JSON file",
        ) from None
    return parse_json(text, file=path)


def same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_folder(path: Path, *, option: str, what: str) -> None:
    """Refuse an output folder that exists as a file (before any work is done).

    Raises:
        OutputError: ``path`` exists and is not a folder; the message says ``what`` it is.
    """
    if path.exists() and not path.is_dir():
        raise OutputError(
            f"{what} is a file",
            path=option,
            value=str(path),
            expected="a folder (created if missing)",
        )


def refuse_overwrite(path: Path, protected: Iterable[str | Path | None], what: str) -> None:
    for other in protected:
        if other is None:
            continue
        other = Path(other)
        if path.resolve() == other.resolve() or same_file(path, other):
            raise OutputError(
                f"refusing to overwrite {what}",
                file=path,
                value=str(other),
                expected="an output path different from the input files",
            )


def refuse_existing(output: Path, force: bool, *, option: str = "-o") -> None:
    """Refuse to replace an existing ``output`` unless ``force`` (a command's ``--force``).

    The commands that write one file (simulate, the imports, export) all refuse this way,
    with one message naming the ``option`` and the path.

    Raises:
        OutputError: ``output`` exists and ``force`` is false.
    """
    if output.exists() and not force:
        raise OutputError(
            "output exists", path=option, value=str(output), expected="a new file, or --force"
        )


def make_folder(folder: Path) -> Path:
    """Create ``folder`` (and its parents) for outputs.

    Raises:
        OutputError: it cannot be created (read-only, a file in the way, a full disk).
    """
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(
            f"cannot create the output folder ({exc.strerror or exc})",
            file=folder,
            show_value=False,
            expected="a folder that can be written",
        ) from None
    return folder


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_atomic(path: Path, write: Callable[[IO[Any]], Any], *, binary: bool) -> None:
    """Write through ``write`` into a temporary file next to ``path``, then ``os.replace``.

    On any failure the temporary file is removed and an existing ``path`` is untouched.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        if path.exists():
            os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        mode, options = ("wb", {}) if binary else ("w", {"encoding": "utf-8", "newline": "\n"})
        with os.fdopen(fd, mode, **options) as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OutputError(
                f"cannot write the file ({exc})", file=path, show_value=False
            ) from exc
        if isinstance(exc, (ValueError, TypeError)):
            raise OutputError(
                f"cannot write the document as JSON ({exc})",
                file=path,
                show_value=False,
                expected="finite numbers and JSON types only",
            ) from exc
        raise
    _fsync_folder(path.parent)
    _remove_stale_temporaries(path)


def _remove_stale_temporaries(path: Path) -> None:
    """Remove the temporary files a killed writer of ``path`` left (its process gone)."""
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*-*.tmp"):
        pid = stale.name[len(path.name) + 2 :].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                stale.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


def write_json_atomic(doc: Any, path: str | Path) -> None:
    """Write a JSON document atomically: indent 2, floats by ``repr``, UTF-8, final newline.

    Raises:
        OutputError: the document holds NaN / Infinity or a non-JSON value, or the
            file cannot be written; an existing file at ``path`` is then untouched.
    """

    def dump(stream: IO[str]) -> None:
        json.dump(doc, stream, indent=2, allow_nan=False, ensure_ascii=False)
        stream.write("\n")

    _write_atomic(Path(path), dump, binary=False)


def write_bytes_atomic(data: bytes, path: str | Path) -> None:
    """Write bytes (e.g. a PNG from ``cv2.imencode``) atomically, creating parent folders.

    Raises:
        OutputError: the file cannot be written; an existing file is then untouched.
    """
    _write_atomic(Path(path), lambda stream: stream.write(data), binary=True)


def write_text_atomic(text: str, path: str | Path) -> None:
    """Write UTF-8 text atomically (``\\n`` line ends), creating parent folders.

    Raises:
        OutputError: the file cannot be written; an existing file is then untouched.
    """
    _write_atomic(Path(path), lambda stream: stream.write(text), binary=False)


def csv_text(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A CSV table (the csv module's quoting, ``\\n`` line ends); floats by ``repr``."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([[_cell(value) for value in row] for row in rows])
    return buffer.getvalue()


def write_csv_atomic(
    header: Sequence[str], rows: Iterable[Sequence[Any]], path: str | Path
) -> Path:
    """Write a CSV table atomically (:func:`csv_text`); returns the path."""
    path = Path(path)
    write_text_atomic(csv_text(header, rows), path)
    return path


def _cell(value: Any) -> Any:
    # numpy floats print as np.float64(...) under repr in numpy 2; the csv module uses
    # str(), which for Python and numpy floats alike is the shortest exact form.
    return float(value) if hasattr(value, "dtype") and value.dtype.kind == "f" else value
