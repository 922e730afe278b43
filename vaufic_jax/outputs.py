"""Result folders that never lose or mix a run: atomic files, a lock, a run manifest.

    with outputs.OutDir(path, run={"seed": 0, ...}, force=False) as out:
        if out.state == "done":                  # this run already finished here
            ...
        out.write_json("summary.json", summary)  # temporary name, then rename
        with out.target("loss.png") as tmp:      # any writer: it writes tmp, we rename
            fig.savefig(tmp)
        out.complete()

A folder belongs to one run at a time:

- `DIR/.lock` holds the owner's pid, host, command and start. It is taken with `flock`
  (released by the kernel when the owner dies, however it dies), so a second process into
  the same folder is refused at once (`OutDirBusyError`). A lock file left by a dead owner is
  stale: it is reported (`StaleLockWarning`) and taken over.
- `DIR/run.json` (the manifest) says which run the folder holds (`run`: what the results
  depend on), its status ("running", "partial": stopped before the end, "complete"), its
  progress (e.g. rows expected and written) and its provenance (command, commit, dirty tree,
  machine, date: `provenance`).
- Opening a folder gives `state`: "new" (empty, or cleared with force), "resume" (the same
  run, not finished: the caller continues it) or "done" (the same run, finished). A folder
  that holds another run, or files of no run, is refused (`OutDirConflictError`, naming the
  fields that differ) unless `force`, which first removes the earlier run's outputs.
- Every file is written to a temporary name in the folder and renamed when complete, so a
  reader never sees half a file, and a killed run leaves the last complete version.

"The same run" is `run` compared as JSON; callers put in it what their results depend on
(settings, gains, the commit where rows must be bit-identical).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fcntl
import functools
import hashlib
import json
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import warnings
from collections.abc import Iterator
from typing import Any

from vaufic_jax.errors import Error

MANIFEST = "run.json"
LOCK = ".lock"
# What counts as code in `code_version`'s diff (not the tracked results a run rewrites).
CODE_FILES = ("*.py", "*.xml", "*.toml", "*.sh")
_TMP = ".tmp-"  # the infix of `atomic_target`'s temporary names
_ROOT = pathlib.Path(__file__).resolve().parents[1]


class OutDirError(Error, RuntimeError):
    """A result folder cannot be used for this run."""


class OutDirBusyError(OutDirError):
    """Another live process holds the folder's lock."""


class OutDirConflictError(OutDirError):
    """The folder holds another run's results (or files of no run) and force was not given."""


class StaleLockWarning(UserWarning):
    """A lock file was left by a process that is gone; it is taken over."""


# ---------------------------------------------------------------------------------------------
# Atomic files


@contextlib.contextmanager
def atomic_target(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside `path`; rename it onto `path` if the block completes
    (fsynced first), remove it if the block raises. A block that wrote nothing (a renderer
    that gave up) leaves `path` as it was. The temporary name keeps the suffix, so writers
    that pick a format by it (matplotlib, numpy, imageio) still work."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.stem}{_TMP}{os.getpid()}{path.suffix}")
    try:
        yield tmp
        if tmp.exists():
            fsync_file(tmp)
            os.replace(tmp, path)
            fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def fsync_file(path: pathlib.Path) -> None:
    """Make a file's content durable before it is renamed into place."""
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def fsync_dir(folder: pathlib.Path) -> None:
    """Make a rename in `folder` durable (its directory entry on disk)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike, data: str | bytes) -> pathlib.Path:
    """Write text or bytes to `path` atomically (`atomic_target`)."""
    path = pathlib.Path(path)
    with atomic_target(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def dumps(doc: Any, indent: int = 1) -> str:
    """JSON of a result (numpy / jax scalars and arrays as numbers and lists; dataclasses as
    dicts; NaN kept as NaN, which Python's json reads back)."""
    return json.dumps(doc, indent=indent, default=_json_default) + "\n"


def _json_default(o: Any) -> Any:
    import numpy as np

    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, pathlib.PurePath):
        return str(o)
    if hasattr(o, "__array__"):
        a = np.asarray(o)
        return a.item() if a.ndim == 0 else a.tolist()
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    """JSON from `path`; an unreadable or truncated file raises OutDirError naming it."""
    path = pathlib.Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutDirError(f"{what} {path} is unreadable ({type(e).__name__}: {e})") from e


# ---------------------------------------------------------------------------------------------
# Provenance


@functools.cache
def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(_ROOT), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def commit() -> dict[str, Any]:
    """{"commit": HEAD of the repository the package runs from (None outside a checkout),
    "dirty": whether tracked files differ from it}."""
    head = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if head else None
    return {"commit": head, "dirty": None if status is None else bool(status)}


@functools.cache
def code_version() -> dict[str, Any]:
    """The code a result depends on: the commit and, where tracked files differ from it,
    the sha1 of their diff (two runs with the same uncommitted edits ran the same code)."""
    c = commit()
    diff = _git("diff", "HEAD", "--", *CODE_FILES) if c["dirty"] else None
    return {
        "commit": c["commit"],
        "diff_sha1": hashlib.sha1(diff.encode()).hexdigest() if diff else None,
    }


def file_identity(path: pathlib.Path) -> Any:
    """What a run reads from `path`: a file by its content (sha1), a folder by its files'
    names, sizes and contents' sha1 (so a changed input makes another run), else the path."""
    path = pathlib.Path(path)
    if path.is_file():
        return {"path": str(path), "sha1": hashlib.sha1(path.read_bytes()).hexdigest()}
    if path.is_dir():
        h = hashlib.sha1()
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(f"{f.relative_to(path)}:{f.stat().st_size}:".encode())
            h.update(hashlib.sha1(f.read_bytes()).digest())
        return {"path": str(path), "sha1": h.hexdigest()}
    return str(path)


def provenance(command: list[str] | None = None) -> dict[str, Any]:
    """Where a result comes from: the command, the commit (and a dirty flag), the machine
    and the date (`report.machine`)."""
    from vaufic_jax import report

    cmd = " ".join([pathlib.Path(sys.executable).name, *sys.argv]) if command is None else command
    mach = report.machine()
    return {"command": cmd, **commit(), "machine": mach, "date": mach["date"]}


def diff_fields(saved: Any, now: Any, prefix: str = "") -> list[str]:
    """The dotted names of the fields where two JSON documents differ, with both values:
    ["n: 32 (saved) vs 48 (now)", ...]."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out = []
        for k in [*saved, *(k for k in now if k not in saved)]:
            name = f"{prefix}.{k}" if prefix else str(k)
            if k not in now:
                out.append(f"{name}: {_short(saved[k])} (saved) vs absent (now)")
            elif k not in saved:
                out.append(f"{name}: absent (saved) vs {_short(now[k])} (now)")
            else:
                out += diff_fields(saved[k], now[k], name)
        return out
    if saved == now:
        return []
    return [f"{prefix or 'value'}: {_short(saved)} (saved) vs {_short(now)} (now)"]


def _short(v: Any, limit: int = 60) -> str:
    s = json.dumps(v, default=str)
    return s if len(s) <= limit else s[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
# The lock


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FolderLock:
    """An exclusive lock on a folder: `DIR/.lock`, held with `flock` while the owner lives.

    acquire() raises OutDirBusyError when a live process holds it (its pid, host, command
    and start in the message) and warns StaleLockWarning when it takes over a lock file whose
    owner is gone. The holder's details are written into the file for the reader of the
    message (and for a lock on another host, where flock may not reach: there a file whose
    host is not this one is treated as held)."""

    def __init__(self, folder: pathlib.Path) -> None:
        self.path = pathlib.Path(folder) / LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutDirBusyError(self._busy_message(self._holder())) from None
            try:  # the file may have been unlinked by its last owner after we opened it
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        holder = self._holder()
        if holder and holder.get("host") not in (None, socket.gethostname()):
            os.close(fd)
            raise OutDirBusyError(
                self._busy_message(holder) + " (another host: remove the lock file if that "
                "run is gone)"
            )
        if holder and holder.get("pid") != os.getpid():
            warnings.warn(
                f"{self.path}: stale lock of pid {holder.get('pid')} on {holder.get('host')} "
                f"(started {holder.get('started')}), which is gone; taking it over",
                StaleLockWarning,
                stacklevel=3,
            )
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": _now(),
                "command": " ".join(sys.argv)}  # fmt: skip
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self._fd)
        self._fd = None

    def _holder(self) -> dict[str, Any] | None:
        try:
            text = self.path.read_text()
        except OSError:
            return None
        try:
            doc = json.loads(text) if text.strip() else None
        except json.JSONDecodeError:
            return None
        return doc if isinstance(doc, dict) else None

    def _busy_message(self, holder: dict[str, Any] | None) -> str:
        folder = self.path.parent
        if not holder:
            return f"{folder} is in use by another process (its lock file {self.path} is held)"
        return (
            f"{folder} is in use by pid {holder.get('pid')} on {holder.get('host')} since "
            f"{holder.get('started')} ({holder.get('command')!s:.120}); wait for it to end, or "
            "write to another --out"
        )


# ---------------------------------------------------------------------------------------------
# The folder


def _plain_name(name: str) -> bool:
    """A name directly inside the folder (a manifest's outputs never reach outside it)."""
    return name not in ("", ".", "..") and "/" not in name and "\\" not in name


class OutDir:
    """A result folder owned by one run for the duration of a `with` block (module doc).

    path: the folder (made if missing). run: what the results depend on (JSON-able).
    force: replace whatever the folder holds (the earlier run's outputs are removed).
    adopt: for folders written before manifests existed: a function of the folder that
      returns the run it holds (or None), e.g. read from a tuning checkpoint.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        run: dict[str, Any],
        force: bool = False,
        adopt: Any = None,
    ) -> None:
        self.path = pathlib.Path(path)
        self.run = json.loads(dumps(run))
        self.force = force
        self._adopt = adopt
        self._lock = FolderLock(self.path)
        self.state = "new"
        self.prior: dict[str, Any] | None = None
        self.manifest: dict[str, Any] = {}

    # -- opening

    def __enter__(self) -> OutDir:
        if self.path.exists() and not self.path.is_dir():
            raise OutDirConflictError(f"{self.path} is a file, not a folder: choose another --out")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self._lock.acquire()
        except OSError as e:  # not writable, no flock on this filesystem, ...
            raise OutDirError(
                f"cannot use {self.path} as a result folder ({type(e).__name__}: {e}): choose "
                "another --out"
            ) from e
        try:
            self._open()
        except BaseException:
            self._lock.release()
            raise
        return self

    def _open(self) -> None:
        try:
            prior = self._read_prior()
        except Error:
            if not self.force:
                raise
            prior = None  # unreadable: --force replaces the folder whole
        others = [p for p in self.path.iterdir() if p.name not in (LOCK, MANIFEST)]
        if prior is None and not others:
            self.state = "new"
        elif self.force:
            self._clear(prior)
            self.state, prior = "new", None
        elif prior is None:
            names = ", ".join(sorted(p.name for p in others)[:5])
            raise OutDirConflictError(
                f"{self.path} is not empty ({names}{', ...' if len(others) > 5 else ''}) and "
                "holds no run manifest: choose another --out, or --force to replace its files"
            )
        elif prior.get("run") != self.run:
            diff = diff_fields(prior.get("run"), self.run)
            raise OutDirConflictError(
                f"{self.path} holds another run ({prior.get('status')}, "
                f"{prior.get('provenance', {}).get('date')}): {'; '.join(diff[:6])}"
                f"{'; ...' if len(diff) > 6 else ''}. Choose another --out, or --force to replace it"
            )
        else:
            self.state = "done" if prior.get("status") == "complete" else "resume"
        self.prior = prior
        started = _now() if self.state == "new" else prior.get("started", _now())
        self.manifest = {
            "status": "complete" if self.state == "done" else "running",
            "run": self.run,
            "provenance": provenance(),
            "started": started,
            "outputs": sorted(set((prior or {}).get("outputs", []))),
            "progress": dict((prior or {}).get("progress", {})),
        }
        if self.state != "done":
            self._write_manifest()

    def _read_prior(self) -> dict[str, Any] | None:
        path = self.path / MANIFEST
        if path.exists():
            doc = read_json(path, "run manifest")
            if not isinstance(doc, dict) or "run" not in doc:
                raise OutDirError(f"{path} is not a run manifest: --force to replace the folder")
            return doc
        if self._adopt is not None:
            run = self._adopt(self.path)
            if run is not None:  # (no outputs list: --force clears such a folder whole)
                return {"run": run, "status": "partial", "progress": {}}
        return None

    def _clear(self, prior: dict[str, Any] | None) -> None:
        """Remove an earlier run's outputs before this run writes anything: those its
        manifest names and any temporary file a killed writer left; every entry of a folder
        without a readable manifest (nothing says which files are whose)."""
        if prior is None or "outputs" not in prior:
            names = {p.name for p in self.path.iterdir()}
        else:
            names = {n for n in prior["outputs"] if isinstance(n, str) and _plain_name(n)}
            names |= {MANIFEST} | {p.name for p in self.path.iterdir() if _TMP in p.name}
        for name in names - {LOCK}:
            p = self.path / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)

    def reopen(self) -> None:
        """Run again over a finished run of the same settings (e.g. re-evaluate a finished
        tuning run): the folder is marked running until `complete`."""
        if self.manifest["status"] == "complete":
            self.manifest["status"] = "running"
            self._write_manifest()

    # -- writing

    def file(self, name: str) -> pathlib.Path:
        """The path of output `name` (recorded in the manifest; a sub-folder may be named)."""
        top = pathlib.PurePosixPath(name).parts[0]
        if top not in self.manifest["outputs"]:
            self.manifest["outputs"] = sorted({*self.manifest["outputs"], top})
            self._write_manifest()
        path = self.path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    @contextlib.contextmanager
    def target(self, name: str) -> Iterator[pathlib.Path]:
        """A temporary path that becomes output `name` when the block completes."""
        with atomic_target(self.file(name)) as tmp:
            yield tmp

    def write_text(self, name: str, text: str) -> pathlib.Path:
        return write_atomic(self.file(name), text)

    def write_json(self, name: str, doc: Any) -> pathlib.Path:
        """Write `doc` as JSON; a dict without "provenance" gets this run's (command, commit,
        dirty, machine, date)."""
        if isinstance(doc, dict) and "provenance" not in doc:
            doc = {**doc, "provenance": self.manifest["provenance"]}
        return write_atomic(self.file(name), dumps(doc))

    def progress(self, **values: Any) -> None:
        """Record progress in the manifest (e.g. n_expected, n_written)."""
        self.manifest["progress"].update(values)
        self._write_manifest()

    def complete(self, **values: Any) -> None:
        """Mark the run complete (call after its last output is written)."""
        self.manifest["progress"].update(values)
        self.manifest["status"] = "complete"
        self.manifest["finished"] = _now()
        self._write_manifest()

    def _write_manifest(self) -> None:
        write_atomic(self.path / MANIFEST, dumps(self.manifest))

    # -- closing

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.manifest.get("status") == "running":
                self.manifest["status"] = "partial"
                self.manifest["stopped"] = _now()
                if exc_type is not None:
                    self.manifest["error"] = f"{exc_type.__name__}: {exc}"[:500]
                self._write_manifest()
                if exc_type is KeyboardInterrupt:
                    print(
                        f"interrupted: {self.path} keeps what was finished "
                        f"({self._progress_text()}); the same command resumes it where it "
                        "can, --force starts over",
                        file=sys.stderr,
                    )
        finally:
            self._lock.release()

    def _progress_text(self) -> str:
        p = self.manifest.get("progress", {})
        return ", ".join(f"{k} {v}" for k, v in p.items()) or "nothing yet"
