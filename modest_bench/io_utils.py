"""Atomic writes: write to a temporary file beside the target, then rename, so a killed
run never leaves a truncated file that looks finished.

Also the house rules every verb shares: outputs get the modes the umask gives any file
the user writes (``mkstemp``/``mkdtemp`` alone would give 0600/0700); a folder is
replaced only when it holds the marker its verb wrote (:func:`owned`); label and list
files are read through :func:`read_text` (BOM stripped, binary refused).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _umask() -> int:
    try:  # Linux says it without changing it (os.umask would, for every thread at once)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def share_mode(path, folder: bool = False) -> None:
    """Give ``path`` the mode ``open``/``mkdir`` would have given it under the umask."""
    os.chmod(path, (0o777 if folder else 0o666) & ~_umask())


@contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path in the target's folder; rename it onto `path` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    share_mode(tmp)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path, obj, indent: int | None = 2) -> None:
    write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def save_npy(path, array: np.ndarray) -> None:
    with atomic_path(path, suffix=".npy") as tmp:
        np.save(tmp, array)


def write_jsonl(path, rows) -> None:
    write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def read_json_if_exists(path):
    """The JSON document at ``path``, or None when there is no file; bad JSON names the file."""
    from .errors import ContractError

    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ContractError(f"not valid JSON ({e.msg})", path) from None


def read_jsonl(path, with_lines: bool = False) -> list:
    """The rows of a JSON-lines file (blank lines skipped); with ``with_lines``, (line, row)."""
    from .errors import ContractError

    rows = []
    for i, line in enumerate(read_text(path).splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise ContractError(f"not valid JSON ({e.msg})", path, i) from None
        rows.append((i, row) if with_lines else row)
    return rows


def read_text(path, what: str = "file", max_lines: int | None = None) -> str:
    """The text of a label, list or table file: UTF-8, a leading BOM dropped (an editor's
    BOM would otherwise glue itself to the first field and lose that line), and a file
    that is not text refused with the byte that gives it away. With ``max_lines``, a
    longer file is refused before it is decoded (memory stays bounded)."""
    from .errors import ContractError

    data = Path(path).read_bytes()
    lines = data.count(b"\n") if max_lines is not None else 0
    if max_lines is not None and lines > max_lines:
        raise ContractError(f"{lines} lines; at most {max_lines} are read from a {what}", path)
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    nul = data.find(b"\0")
    if nul >= 0:
        raise ContractError(f"not a text {what} (NUL byte at offset {nul})", path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ContractError(f"not a text {what} (byte 0x{data[e.start]:02x} at offset {e.start} "
                            "is not UTF-8)", path) from None


# ----------------------------------------------------------------------------- ownership
#: the marker a verb leaves in a folder it made; only a folder holding it may be replaced
OWNER_FILE = ".modest-bench.json"


def owned(folder, kind: str, marker: str = OWNER_FILE, legacy=None) -> bool:
    """True when ``folder/marker`` is a JSON object whose ``kind`` is ``kind``: the proof
    that modest-bench itself wrote the folder, which ``--overwrite`` needs (the one rule for
    what any verb may delete). ``legacy(obj)`` recognises the same marker as written before
    it had a kind."""
    p = Path(folder) / marker
    try:
        obj = json.loads(p.read_text()) if p.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    if not isinstance(obj, dict):
        return False
    return obj.get("kind") == kind or ("kind" not in obj and legacy is not None and bool(legacy(obj)))


def mark_owned(folder, kind: str) -> None:
    write_json(Path(folder) / OWNER_FILE, {"kind": kind, "written_by": "modest-bench"})


def check_replaceable(folder, kind: str, marker: str = OWNER_FILE, what: str = "folder", legacy=None) -> bool:
    """Whether ``folder`` holds something to replace (False: absent or empty). Raises
    ConfigError when it holds files but not the marker of ``kind``."""
    from .errors import ConfigError

    folder = Path(folder)
    if not folder.exists():
        return False
    if not folder.is_dir():
        raise ConfigError(f"{folder}: exists and is not a folder")
    if not any(folder.iterdir()):
        return False
    if not owned(folder, kind, marker, legacy):
        raise ConfigError(f"{folder}: not empty and not a {what} written by modest-bench "
                          f"(no {marker} of kind {kind!r}); refusing to delete it, choose another path")
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def tmp_dir(path) -> Path:
    """A temporary folder beside ``path`` named ``.NAME.tmp-PID-XXXX``; folders of that
    name whose process is gone (a kill -9) are removed first, so they never pile up."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}.tmp-"
    for old in path.parent.glob(prefix + "*"):
        pid = old.name[len(prefix):].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)) and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=path.parent))
    share_mode(tmp, folder=True)
    return tmp


@contextmanager
def atomic_dir(path, overwrite: bool = False, kind: str = "output", marker: str = OWNER_FILE, legacy=None):
    """Build a folder under a temporary name and rename it into place when complete.

    The folder gets the ownership marker of ``kind`` (unless ``marker`` names a file the
    caller writes itself); an existing ``path`` is replaced only with ``overwrite`` and
    when it is empty or holds that marker (:func:`check_replaceable`)."""
    from .errors import ConfigError

    path = Path(path)
    if path.exists() and not overwrite and (not path.is_dir() or any(path.iterdir())):
        raise ConfigError(f"{path}: exists; pass --overwrite to replace it")
    check_replaceable(path, kind, marker, legacy=legacy)
    tmp = tmp_dir(path)
    try:
        if marker == OWNER_FILE:
            mark_owned(tmp, kind)
        yield tmp
        if path.exists():
            check_replaceable(path, kind, marker, legacy=legacy)
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
