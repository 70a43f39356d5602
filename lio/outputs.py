"""A result folder that always describes one run: results are staged, then moved into place.

A command writes every file into a hidden staging folder inside ``--out``. Only when the set
is complete does ``commit`` move it into ``--out``. Each command records the files it wrote
in a hidden manifest, ``.lio-<kind>.json`` (``kind`` is ``run``, ``tune``, ``batch``, ...), so
that the next one knows which files are its own:

- a file or folder at one of the command's result names that the manifest does not list is
  the user's: the folder is refused, with or without ``--overwrite``;
- the files of an earlier run of the same kind are refused without ``--overwrite`` (or taken
  over, for commands that continue their earlier work: ``resume``); with it they are
  replaced as one set: moved aside into a hidden folder, the new ones moved in, the old
  removed. A file of the earlier set that the new run does not write goes with its set.

A failed or interrupted command that never commits leaves ``--out`` as it was; a crash during
the commit leaves both sets on disk (hidden folders ``.lio-staging-*`` and
``.lio-replaced-*``), never half of one. A symlink with a result name is moved as a link:
nothing is written or deleted through it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path

from lio.errors import OutputError

STAGING_PREFIX = ".lio-staging-"
REPLACED_PREFIX = ".lio-replaced-"
MANIFEST_PREFIX = ".lio-"
# Written before manifests existed: a run's report.json listed its files, and Scans/ held
# the keyframe scans under these names.
_LEGACY_SCAN_NAME = re.compile(r"^\d{6}\.pcd$")
NAME_MAX_BYTES = 255
PATH_MAX_BYTES = 4000


def manifest_path(out_dir: Path, kind: str) -> Path:
    return Path(out_dir) / f"{MANIFEST_PREFIX}{kind}.json"


def _read_manifest(out_dir: Path, kind: str) -> dict[str, dict | None] | None:
    """{relative path (posix): what it was when written, or None} an earlier command of
    ``kind`` wrote into ``out_dir``; None when there is no readable manifest."""
    try:
        data = json.loads(manifest_path(out_dir, kind).read_text(encoding="utf-8"))
        files = data["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if isinstance(files, list) and all(isinstance(f, str) for f in files):
        return dict.fromkeys(files)
    if isinstance(files, dict) and all(isinstance(f, str) for f in files):
        return {f: m if isinstance(m, dict) else None for f, m in files.items()}
    return None


# Small files (plots, YAML, JSON, short trajectories) are recognised by their content as well:
# one the user replaced with their own is theirs, even at the same name. Larger ones (maps,
# scans) by their size, so that checking a big run folder stays cheap.
HASHED_MAX_BYTES = 256 << 10
# Files that record an execution (wall-clock times, log lines): known by name alone, so that
# the manifest of a rerun is the same bytes, as the results are.
MEASURED_FILES = frozenset({"run.log", "timing.json", "timing.png"})


def _fingerprint(path: Path) -> dict | None:
    """What identifies the file at ``path`` as the one written: its size and, for small files,
    the SHA-256 of its content; {"dir": true} for a folder; None when absent or measured."""
    import hashlib

    if path.name in MEASURED_FILES:
        return None
    try:
        st = os.lstat(path)
    except OSError:
        return None
    if os.path.isdir(path) and not os.path.islink(path):
        return {"dir": True}
    meta = {"size": st.st_size}
    if st.st_size <= HASHED_MAX_BYTES and not os.path.islink(path):
        with contextlib.suppress(OSError):
            meta["sha256"] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return meta


def _unchanged(path: Path, meta: dict | None) -> bool:
    """The file at ``path`` is still the one the manifest recorded."""
    if meta is None or meta.get("dir") or meta.get("live"):
        return True
    try:
        st = os.lstat(path)
    except OSError:
        return True  # gone: nothing of anyone's to protect
    if st.st_size != meta.get("size"):
        return False
    if "sha256" not in meta:
        return True
    import hashlib

    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest() == meta["sha256"]
    except OSError:
        return False


def _legacy_run_files(out_dir: Path) -> set[str]:
    """A run folder from before manifests: the files its report.json lists, and in Scans/ the
    keyframe scans by their names."""
    try:
        report = json.loads((Path(out_dir) / "report.json").read_text(encoding="utf-8"))
        names = report.get("files") if isinstance(report, dict) else None
    except (OSError, ValueError):
        return set()
    if not isinstance(names, list):
        return set()
    found = {n for n in names if isinstance(n, str) and "/" not in n}
    scans = Path(out_dir) / "Scans"
    if "Scans" in found and scans.is_dir() and not scans.is_symlink():
        found |= {f"Scans/{p.name}" for p in scans.iterdir() if _LEGACY_SCAN_NAME.match(p.name) and p.is_file()}
    return found


def _legacy_tune_files(out_dir: Path) -> set[str]:
    """A study folder from before manifests: its study.db (an SQLite file), the trial
    folders and the summary files beside it."""
    study = Path(out_dir) / "study.db"
    try:
        with study.open("rb") as f:
            if f.read(16) != b"SQLite format 3\x00":
                return set()
    except OSError:
        return set()
    names = ("trials.csv", "best.yaml", "best_params.yaml", "history.png", "importances.png", "pareto.png")
    return {"study.db", "trials", "trials/**", *(n for n in names if (Path(out_dir) / n).is_file())}


def owned_files(out_dir: Path, kind: str) -> set[str]:
    """What earlier commands of ``kind`` wrote into ``out_dir`` and is still as they wrote it
    (relative paths; ``folder/**`` claims a whole folder)."""
    found = _read_manifest(out_dir, kind)
    if found is None and kind == "run":
        return _legacy_run_files(out_dir)
    if found is None and kind == "tune":
        return _legacy_tune_files(out_dir)
    if not found:
        return set()
    return {rel for rel, meta in found.items() if rel.endswith("/**") or _unchanged(Path(out_dir) / rel, meta)}


def _tree(path: Path, rel: str) -> list[str]:
    """``rel`` and every path below it (a folder's content; links are not followed)."""
    out = [rel]
    if path.is_dir() and not path.is_symlink():
        for child in sorted(path.iterdir()):
            out += _tree(child, f"{rel}/{child.name}")
    return out


def _is_ours(rel: str, ours: set[str]) -> bool:
    """``rel`` is listed, or lies under a folder claimed whole (``folder/**``)."""
    if rel in ours or f"{rel}/**" in ours:
        return True
    parts = rel.split("/")
    return any("/".join(parts[:k]) + "/**" in ours for k in range(1, len(parts)))


def claim(out_dir: Path, kind: str, entries: set[str] | list[str], live: bool = False) -> None:
    """Add ``entries`` to the manifest of ``kind`` now, before they are written: a folder
    given as ``folder/**`` is claimed with whatever will be in it (a study's trial folders,
    written by workers, stay the study's even if the command is killed). ``live``: files the
    command goes on updating, known by name only."""
    write_manifest(out_dir, kind, owned_files(out_dir, kind) | set(entries), set(entries) if live else frozenset())


def _shown(names: list[str]) -> str:
    return ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")


def check_path(out_dir: Path, option: str = "--out") -> None:
    """A path the system can hold: no name over 255 bytes, not longer than PATH_MAX."""
    raw = os.fsencode(Path(out_dir).absolute())
    if len(raw) > PATH_MAX_BYTES:
        raise OutputError(f"{option} is a path of {len(raw)} bytes; the system takes at most {PATH_MAX_BYTES}")
    long = [p for p in raw.split(b"/") if len(p) > NAME_MAX_BYTES]
    if long:
        raise OutputError(
            f"{option} has a folder name of {len(long[0])} bytes ({os.fsdecode(long[0][:40])}...); "
            f"a name takes at most {NAME_MAX_BYTES}: choose a shorter one"
        )


def check_folder(
    out_dir: Path, names: tuple[str, ...], overwrite: bool, kind: str = "run", resume: bool = False
) -> None:
    """``out_dir`` can take the results of a command of ``kind``; see the module docstring.

    ``names`` are the names the command may write. Read-only: nothing is created here (the
    folder itself is made by ``ResultStage.open``). ``resume``: the earlier results of the
    same kind are taken over without ``overwrite`` (a study or batch that goes on).
    """
    out_dir = Path(out_dir)
    check_path(out_dir)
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
    if not out_dir.is_dir():
        return
    ours = owned_files(out_dir, kind)
    foreign, earlier = [], []
    for name in names:
        path = out_dir / name
        if not os.path.lexists(path):
            continue
        if name not in ours and f"{name}/**" not in ours:
            foreign.append(name)
            continue
        earlier.append(name)
        foreign += [p for p in _tree(path, name) if not _is_ours(p, ours)]
    if foreign:
        raise OutputError(
            f"output folder {out_dir} holds {_shown(foreign)}, which lio {kind} did not write; lio never "
            "replaces your files, also not with --overwrite: move them away or choose another --out"
        )
    if earlier and not overwrite and not resume:
        raise OutputError(
            f"output folder {out_dir} already holds results ({_shown(earlier)}); use --overwrite to "
            "replace them, or choose another --out"
        )


LIVE = {"live": True}  # a file the command goes on updating (a study's database): known by name


def write_manifest(
    out_dir: Path, kind: str, files: set[str] | list[str], live: set[str] | frozenset = frozenset()
) -> None:
    """Record ``files`` (relative paths, as they are on disk now) as written by ``kind`` in
    ``out_dir``, atomically. ``live`` files, and those an earlier manifest marked so, are
    recorded by name only."""
    path = manifest_path(out_dir, kind)
    before = _read_manifest(out_dir, kind) or {}
    live = set(live) | {rel for rel, meta in before.items() if meta == LIVE}
    entries = {
        rel: (LIVE if rel in live else None if rel.endswith("/**") else _fingerprint(Path(out_dir) / rel))
        for rel in sorted(files)
    }
    text = json.dumps({"kind": kind, "files": entries}, indent=0) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=out_dir)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # as the result files: mkstemp makes it private
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class ResultStage:
    """Staging folder for one command's results in ``out_dir``; see the module docstring.

    ``names`` are the names this command may write, ``family`` every name a result set of its
    kind may hold (default ``names``): the earlier set's files at those names are replaced as a
    whole, also those this command does not write again. ``adopt(rel)`` records a file or
    folder the command wrote into ``out_dir`` directly (not staged), so the manifest lists it
    as the command's own.
    """

    def __init__(
        self,
        out_dir: Path,
        names: tuple[str, ...],
        overwrite: bool,
        kind: str = "run",
        resume: bool = False,
        family: tuple[str, ...] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.names = tuple(names)  # what this command may write
        self.family = tuple(family) if family is not None else self.names  # what an earlier set of its kind held
        self.overwrite = overwrite
        self.kind = kind
        self.resume = resume
        self.path: Path | None = None  # the staging folder once opened
        self._created = False  # out_dir was made by open()
        self._adopted: set[str] = set()

    def open(self) -> Path:
        check_folder(self.out_dir, self.names, self.overwrite, self.kind, self.resume)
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
        return sorted(n for n in os.listdir(self.path) if n in self.names or n in self.family)

    def adopt(self, rel: str) -> None:
        self._adopted.add(rel)

    def commit(self) -> list[str]:
        """Move the staged results into ``out_dir``, replacing the earlier run's; returns the names."""
        if self.path is None:
            raise RuntimeError("ResultStage.commit before open")
        staged = self.written()
        ours = owned_files(self.out_dir, self.kind)
        in_the_way = [n for n in staged if os.path.lexists(self.out_dir / n) and not _is_ours(n, ours)]
        if in_the_way:  # appeared while we ran: another process, or the user
            raise OutputError(
                f"output folder {self.out_dir} got {_shown(in_the_way)} from elsewhere meanwhile; "
                f"the new results are kept in {self.path}"
            )
        earlier = sorted({p.split("/")[0] for p in ours} & set(self.family))
        earlier = [n for n in earlier if os.path.lexists(self.out_dir / n)]
        if earlier and not (self.overwrite or self.resume):  # appeared while we ran: another process
            raise OutputError(
                f"output folder {self.out_dir} got results of another run meanwhile "
                f"({_shown(earlier)}); the new results are kept in {self.path}"
            )
        new_files = {p for n in staged for p in _tree(self.path / n, n)}
        adopted = {p for rel in self._adopted for p in _tree(self.out_dir / rel, rel)}
        kept = {
            p
            for p in ours
            if p.split("/")[0] not in self.family and os.path.lexists(self.out_dir / p.removesuffix("/**"))
        }
        replaced = None
        try:
            # Until the old set is gone, the manifest lists both: a crash half-way leaves no
            # file of ours looking like the user's.
            write_manifest(self.out_dir, self.kind, ours | new_files | adopted)
            if earlier:
                replaced = Path(tempfile.mkdtemp(prefix=REPLACED_PREFIX, dir=self.out_dir))
                for name in earlier:
                    foreign = [p for p in _tree(self.out_dir / name, name) if not _is_ours(p, ours)]
                    if foreign:
                        raise OutputError(
                            f"{self.out_dir / name} got {_shown(foreign)} from elsewhere meanwhile; "
                            f"nothing of it was moved, and the new results are kept in {self.path}"
                        )
                    os.replace(self.out_dir / name, replaced / name)  # moves a symlink, not its target
            for name in staged:
                os.replace(self.path / name, self.out_dir / name)
            write_manifest(self.out_dir, self.kind, new_files | adopted | kept)
        except OSError as exc:
            raise OutputError(
                f"moving the results into {self.out_dir} failed ({exc.strerror or exc}); "
                f"new results are in {self.path}" + (f", the earlier ones in {replaced}" if replaced else "")
            ) from exc
        if replaced is not None:
            remove_tree(replaced)
        remove_tree(self.path)
        self.path = None
        return staged

    def discard(self) -> None:
        """Remove the staging folder and what it holds (all of it written by this command)."""
        if self.path is not None:
            remove_tree(self.path)
            self.path = None
        try:  # the folder was made for this command and is still empty: leave no trace
            if self._created and self.out_dir.is_dir() and not any(self.out_dir.iterdir()):
                self.out_dir.rmdir()
        except OSError:
            pass


def remove_owned(out_dir: Path, kind: str, names: tuple[str, ...]) -> list[str]:
    """Delete the files an earlier command of ``kind`` wrote at ``names`` in ``out_dir`` (after
    ``check_folder`` found no file of the user's among them); returns what went."""
    ours = owned_files(out_dir, kind)
    gone = []
    for name in names:
        path = Path(out_dir) / name
        if name not in ours or not os.path.lexists(path):
            continue
        if path.is_dir() and not path.is_symlink():
            remove_tree(path)
        else:
            path.unlink()
        gone.append(name)
    write_manifest(out_dir, kind, {p for p in ours if p.split("/")[0] not in gone})
    return gone


def remove_tree(path: Path) -> None:
    """Delete a folder this module made; links inside are removed as links, never followed."""
    shutil.rmtree(path, ignore_errors=True)
