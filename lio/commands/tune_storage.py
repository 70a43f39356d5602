"""Where a ``lio tune`` study lives, checked before anything is written, and who may use it.

- ``check_storage``: ``--storage`` is an Optuna storage this call can open: an RDB URL whose
  driver is installed (an SQLite file that is one, or new), or ``journal:FILE`` naming an
  Optuna journal or a new file; ``study.db`` in ``--out`` by default.
- ``StudyLock``: one ``lio tune`` at a time in a study folder (``flock`` on a hidden file);
  a second call on a busy folder is refused and touches nothing.
- Trials carry their owner (host and pid). A RUNNING trial whose owner on this host is gone
  was interrupted: it is marked failed. One whose owner still runs belongs to another call on
  the same storage, which is refused.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from pathlib import Path

from lio.commands import validate
from lio.errors import ConfigError

STUDY_FILE = "study.db"
JOURNAL_PREFIX = "journal:"
LOCK_FILE = ".lio-tune.lock"
SQLITE_HEADER = b"SQLite format 3\x00"
DRIVER_HINTS = {"postgresql": "psycopg2-binary", "mysql": "pymysql", "mariadb": "pymysql", "oracle": "oracledb"}


def default_storage(out_dir: Path) -> str:
    return f"sqlite:///{(Path(out_dir) / STUDY_FILE).absolute()}"


def check_storage(url: str | None, out_dir: Path) -> str:
    """The storage URL to open, with paths made absolute; ConfigError when it cannot work."""
    if url is None:
        return default_storage(out_dir)
    if not isinstance(url, str) or not url.strip():
        raise ConfigError("--storage is empty: give sqlite:///FILE, journal:FILE or a database URL")
    if url.startswith(JOURNAL_PREFIX):
        return JOURNAL_PREFIX + str(_journal_file(Path(url[len(JOURNAL_PREFIX) :]).expanduser()))
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError):
        raise ConfigError(
            f"--storage {validate.shown(url)} is not a storage URL: give sqlite:///FILE, journal:FILE, or a database "
            "URL such as postgresql://user@host/db"
        ) from None
    backend = parsed.get_backend_name()
    try:
        dialect = parsed.get_dialect()
        (dialect.import_dbapi if hasattr(dialect, "import_dbapi") else dialect.dbapi)()
    except NoSuchModuleError:
        raise ConfigError(
            f"--storage {validate.shown(url)}: '{parsed.drivername}' is no database SQLAlchemy knows; give "
            "sqlite:///FILE, journal:FILE, or a postgresql:// or mysql:// URL"
        ) from None
    except ImportError:
        hint = DRIVER_HINTS.get(backend)
        raise ConfigError(
            f"--storage {validate.shown(url)}: the database driver for '{parsed.drivername}' is not installed"
            + (f" (pip install {hint})" if hint else "")
            + "; or use sqlite:///FILE or journal:FILE"
        ) from None
    if backend == "sqlite":
        if not parsed.database or parsed.database == ":memory:":
            raise ConfigError("--storage: an in-memory SQLite study is lost when the call ends; give sqlite:///FILE")
        return f"sqlite:///{_sqlite_file(Path(parsed.database).expanduser())}"
    return url


def _folder_exists(path: Path, option: str) -> None:
    if not path.parent.is_dir():
        raise ConfigError(f"{option}{path}: folder {path.parent} does not exist; create it or choose another path")
    if path.exists() and not path.is_file():  # /dev/zero, a FIFO: read forever or block
        raise ConfigError(f"{option}{path} is not a regular file; name a file for the study")
    if not _can_write_in(path.parent):
        raise ConfigError(f"{option}{path}: folder {path.parent} is not writable; the study needs to write beside it")
    if path.exists():
        try:
            with path.open("ab"):  # opened, never written: /proc files and read-only files refuse
                pass
        except OSError as exc:
            raise ConfigError(f"{option}{path} cannot be written ({exc.strerror}); name a file for the study") from None


def _can_write_in(folder: Path) -> bool:
    """A file can be made in ``folder`` (tried, then removed): root passes os.access even on /proc."""
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".lio-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True


def _sqlite_file(path: Path) -> Path:
    if path.is_dir():
        raise ConfigError(f"--storage sqlite:///{path} is a folder; name a file")
    _folder_exists(path, "--storage sqlite:///")
    if path.exists():
        try:
            with path.open("rb") as f:
                head = f.read(len(SQLITE_HEADER))
        except OSError as exc:
            raise ConfigError(f"--storage {path} cannot be read ({exc.strerror or exc})") from None
        if head and head != SQLITE_HEADER:
            raise ConfigError(
                f"--storage sqlite:///{path} is not an SQLite database (a file of yours?); it was left as it is: "
                "name a new file or an earlier study's"
            )
    return path.absolute()


def _journal_file(path: Path) -> Path:
    if not str(path) or path.is_dir():
        raise ConfigError(f"--storage journal:{path} is a folder; name a file for the study's journal")
    _folder_exists(path, "--storage journal:")
    if path.exists() and path.stat().st_size:
        try:
            with path.open("rb") as f:
                first = json.loads(f.readline(1 << 20).decode("utf-8"))
            ok = isinstance(first, dict) and "op_code" in first
        except (OSError, ValueError, RecursionError):
            ok = False
        if not ok:
            raise ConfigError(
                f"--storage journal:{path} is not an Optuna journal (a file of yours?); it was left as it is: name a "
                "new file or an earlier study's journal"
            )
    return path.absolute()


def storage_path(url: str) -> Path | None:
    """The file of an SQLite or journal storage (absolute, as ``check_storage`` gives it)."""
    if url.startswith(JOURNAL_PREFIX):
        return Path(url[len(JOURNAL_PREFIX) :])
    if url.startswith("sqlite:///"):
        return Path(url[len("sqlite:///") :])
    return None


def open_storage(url: str):
    """An Optuna storage object for a checked URL."""
    if url.startswith(JOURNAL_PREFIX):
        from optuna.storages import JournalStorage
        from optuna.storages.journal import JournalFileBackend

        return JournalStorage(JournalFileBackend(url[len(JOURNAL_PREFIX) :]))
    from optuna.storages import RDBStorage

    try:
        return RDBStorage(url)
    except Exception as exc:  # noqa: BLE001 - sqlalchemy's OperationalError and others: the database did not open
        why = " ".join(str(getattr(exc, "orig", None) or exc).split()).split(" [SQL:")[0][:160]
        raise ConfigError(
            f"the study's storage {validate.shown(url)} could not be opened as an Optuna study ({type(exc).__name__}: "
            f"{why}); name another --storage, or --out"
        ) from None


class StudyLock:
    """An exclusive lock on a study folder for one call (``flock``, released when the process
    ends, however it ends)."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> None:
        import fcntl

        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = ""
            with contextlib.suppress(OSError, ValueError):
                holder = f" (pid {int(os.pread(self._fd, 32, 0).decode().strip())})"
            os.close(self._fd)
            self._fd = None
            raise ConfigError(
                f"{self.path.parent} is in use by another lio tune{holder}: wait for it to finish, or give another --out"
            ) from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def owner() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid()}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def take_over_running(study) -> int:
    """RUNNING trials of an earlier call that is gone are marked failed; returns how many.
    Raises when a call that still runs owns some (another lio tune on the same storage)."""
    import optuna

    running = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
    me = owner()
    stale = []
    for t in running:
        who = t.user_attrs.get("owner") or {}
        here = who.get("host") == me["host"]
        pid = who.get("pid")
        if here and isinstance(pid, int) and pid != me["pid"] and _alive(pid):
            raise ConfigError(
                f"study '{study.study_name}' has trial {t.number} running in another lio tune (pid {pid}): wait for "
                "it to finish, or give another --study"
            )
        if here or not who:
            stale.append(t)
    for t in stale:
        study._storage.set_trial_user_attr(t._trial_id, "error", "interrupted before it finished")
        study._storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)
    return len(stale)
