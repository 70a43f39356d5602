"""A result folder that always describes one run: results are staged, then moved into place.

A command writes every file into a hidden staging folder inside ``--out``. Only when the set
is complete does ``commit`` move it into ``--out``: with ``--overwrite`` the earlier run's
result files (and only those: names in ``names``) are first moved aside into a hidden folder,
then the new ones moved in, then the old ones removed. A failed or interrupted command that
never commits leaves ``--out`` as it was; a crash during the commit leaves both sets on disk
(hidden folders ``.lio-staging-*`` and ``.lio-replaced-*``), never half of one.

Files of the user's in ``--out`` are never touched, and a symlink with a result name (say
``Scans``) is replaced as a link: nothing is written or deleted through it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from lio.errors import OutputError

STAGING_PREFIX = ".lio-staging-"
REPLACED_PREFIX = ".lio-replaced-"


def check_folder(out_dir: Path, names: tuple[str, ...], overwrite: bool) -> None:
    """``out_dir`` can take the results: not a file, no earlier results unless ``overwrite``.

    Read-only: nothing is created here (the folder itself is made by ``ResultStage.open``).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"output folder {out_dir} cannot be created: a file is in the way; choose another --out")
    parent = next((p for p in (out_dir, *out_dir.parents) if p.exists()), Path("."))
    if not parent.is_dir():
        raise OutputError(f"output folder {out_dir} cannot be created: {parent} is a file; choose another --out")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(
            f"output folder {out_dir} is not writable ({parent} is read-only); fix its permissions "
            "or choose another --out"
        )
    if out_dir.is_dir():
        existing = [n for n in names if os.path.lexists(out_dir / n)]
        if existing and not overwrite:
            shown = ", ".join(existing[:4]) + (", ..." if len(existing) > 4 else "")
            raise OutputError(
                f"output folder {out_dir} already holds results ({shown}); use --overwrite to "
                "replace them, or choose another --out"
            )


class ResultStage:
    """Staging folder for one command's results in ``out_dir``; see the module docstring."""

    def __init__(self, out_dir: Path, names: tuple[str, ...], overwrite: bool) -> None:
        self.out_dir = Path(out_dir)
        self.names = tuple(names)
        self.overwrite = overwrite
        self.path: Path | None = None  # the staging folder once opened
        self._created = False  # out_dir was made by open()

    def open(self) -> Path:
        check_folder(self.out_dir, self.names, self.overwrite)
        try:
            self._created = not self.out_dir.exists()
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=self.out_dir))
        except OSError as exc:
            raise OutputError(
                f"output folder {self.out_dir} cannot be used ({exc.strerror or exc}); choose another --out"
            ) from exc
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.path, 0o777 & ~umask)
        return self.path

    def written(self) -> list[str]:
        """Names staged so far (result names only)."""
        if self.path is None or not self.path.is_dir():
            return []
        return sorted(n for n in os.listdir(self.path) if n in self.names)

    def commit(self) -> list[str]:
        """Move the staged results into ``out_dir``, replacing the earlier run's; returns the names."""
        if self.path is None:
            raise RuntimeError("ResultStage.commit before open")
        staged = self.written()
        earlier = [n for n in self.names if os.path.lexists(self.out_dir / n)]
        if earlier and not self.overwrite:  # appeared while we ran: another process
            raise OutputError(
                f"output folder {self.out_dir} got results of another run meanwhile "
                f"({', '.join(earlier[:4])}); the new results are kept in {self.path}"
            )
        replaced = None
        try:
            if earlier:
                replaced = Path(tempfile.mkdtemp(prefix=REPLACED_PREFIX, dir=self.out_dir))
                for name in earlier:
                    os.replace(self.out_dir / name, replaced / name)  # moves a symlink, not its target
            for name in staged:
                os.replace(self.path / name, self.out_dir / name)
        except OSError as exc:
            raise OutputError(
                f"moving the results into {self.out_dir} failed ({exc.strerror or exc}); "
                f"new results are in {self.path}" + (f", the earlier ones in {replaced}" if replaced else "")
            ) from exc
        if replaced is not None:
            _remove_tree(replaced)
        _remove_tree(self.path)
        self.path = None
        return staged

    def discard(self) -> None:
        """Remove the staging folder and what it holds (all of it written by this command)."""
        if self.path is not None:
            _remove_tree(self.path)
            self.path = None
        try:  # the folder was made for this command and is still empty: leave no trace
            if self._created and self.out_dir.is_dir() and not any(self.out_dir.iterdir()):
                self.out_dir.rmdir()
        except OSError:
            pass


def _remove_tree(path: Path) -> None:
    """Delete a folder this module made; links inside are removed as links, never followed."""
    shutil.rmtree(path, ignore_errors=True)
