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


# A study of a thousand trials on five bags lists about 30 000 files (4-5 MB): anything far
# beyond is not a manifest lio wrote, and checking each of its entries would take minutes.
MAX_MANIFEST_BYTES = 16 << 20
MAX_MANIFEST_ENTRIES = 200_000


class _Damaged(dict):
    """A manifest that is there but cannot be read: nothing in the folder counts as ours."""


def _read_manifest(out_dir: Path, kind: str) -> dict[str, dict | None] | None:
    """{relative path (posix): what it was when written, or None} an earlier command of
    ``kind`` wrote into ``out_dir``; None when there is no manifest, an empty ``_Damaged``
    when there is one that cannot be read (it was edited or cut: no file is taken for ours)."""
    path = manifest_path(out_dir, kind)
    if not os.path.lexists(path):
        return None
    try:
        if not path.is_file() or path.stat().st_size > MAX_MANIFEST_BYTES:
            return _Damaged()
        data = json.loads(path.read_text(encoding="utf-8"))
        files = data["files"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return _Damaged()
    if isinstance(files, dict) and len(files) <= MAX_MANIFEST_ENTRIES and all(isinstance(f, str) for f in files):
        return {f: m if isinstance(m, dict) else None for f, m in files.items()}
    return _Damaged()


# Small files (plots, YAML, JSON, short trajectories) are recognised by their content as well:
# one the user replaced with their own is theirs, even at the same name. Larger ones (maps,
# scans) by their size, so that checking a big run folder stays cheap.
HASHED_MAX_BYTES = 256 << 10
# Files that record an execution (wall-clock times, log lines): known by name alone, so that
# the manifest of a rerun is the same bytes, as the results are.
MEASURED_FILES = frozenset({"run.log", "timing.json", "timing.png"})


def _fingerprint(path: Path) -> dict | None:
    """What identifies the file at ``path`` as the one written: its size and, for small files,
    the SHA-256 of its content; {"dir": true} for a folder; {"measured": true} for a file that
    records an execution (known by its look: see ``_looks_measured``); None when absent."""
    import hashlib

    if path.name in MEASURED_FILES:
        return {"measured": True} if os.path.lexists(path) else None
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


def _looks_measured(path: Path) -> bool:
    """run.log, timing.json and timing.png as lio writes them (their content changes from run
    to run, so they are recognised by their form: a file of the user's at such a name is not)."""
    import re

    try:
        if path.is_symlink() or not path.is_file():
            return False
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    if path.name == "run.log":
        return not head or re.match(rb"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (INFO|WARNING|ERROR) ", head) is not None
    if path.name == "timing.png":
        return head.startswith(b"\x89PNG") and b"Matplotlib" in head
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, TypeError, RecursionError):
        return False
    # A run's timing.json, or the per-method one of lio compare2d and lio loops.
    tables = [data] + (list(data.values()) if isinstance(data, dict) else [])
    return any(isinstance(t, dict) and TIMING_KEYS & set(t) for t in tables)


TIMING_KEYS = frozenset({"wall_time_s", "run_time_s", "real_time_factor", "query_ms", "verify_ms"})


def _looks_like_study(path: Path) -> bool:
    """An SQLite file holding Optuna's tables: the study database lio tune keeps."""
    import sqlite3

    try:
        if path.is_symlink() or not path.is_file():
            return False
        with open(path, "rb") as f:
            if f.read(16) != b"SQLite format 3\x00":
                return False
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
            return (
                db.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='studies'").fetchone() is not None
            )
    except (OSError, sqlite3.Error):
        return False


def _unchanged(path: Path, meta: dict | None) -> bool:
    """The file at ``path`` is still the one the manifest recorded."""
    if meta is not None and meta.get("measured"):
        return not os.path.lexists(path) or _looks_measured(path)
    if meta is not None and meta.get("live"):
        return not os.path.lexists(path) or _looks_like_study(path)
    if meta is None or meta.get("dir"):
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
    if not isinstance(names, list) or report.get("manifest"):  # it had a manifest, since gone: nothing is ours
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
    if not _looks_like_study(study):
        return set()
    found = {"study.db", "trials", "trials/**"}
    csv_path = Path(out_dir) / "trials.csv"
    with contextlib.suppress(OSError, UnicodeDecodeError):
        if csv_path.is_file() and csv_path.read_text(encoding="utf-8")[:20].startswith("number,state,"):
            found.add("trials.csv")
    for name, key in (("best.yaml", "mapping:"), ("best_params.yaml", "lio_sam:")):  # the config files it wrote
        with contextlib.suppress(OSError, UnicodeDecodeError):
            if (Path(out_dir) / name).is_file() and (Path(out_dir) / name).read_text(encoding="utf-8").find(key) >= 0:
                found.add(name)
    return found  # its plots cannot be told from a user's: move them before resuming


def owned_files(out_dir: Path, kind: str) -> set[str]:
    """What earlier commands of ``kind`` wrote into ``out_dir`` and is still as they wrote it
    (relative paths; ``folder/**`` claims a whole folder)."""
    found = _read_manifest(out_dir, kind)
    if found is None and kind == "run":
        return _legacy_run_files(out_dir)
    if found is None and kind == "tune":
        return _legacy_tune_files(out_dir)
    if not found:  # none, or damaged: nothing in the folder is taken for ours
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
    out_dir: Path,
    names: tuple[str, ...],
    overwrite: bool,
    kind: str = "run",
    resume: bool = False,
    remedy: str = "move them away or choose another --out",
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
            f"replaces your files, also not with --overwrite: {remedy}"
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
            # A folder claimed whole while workers wrote into it now lists what they wrote: a file
            # put there later is the user's.
            final = new_files | adopted | kept
            whole = {p for p in final if p.endswith("/**")}
            final = (final - whole) | {
                q for p in whole if (self.out_dir / p[:-3]).is_dir() for q in _tree(self.out_dir / p[:-3], p[:-3])
            }
            write_manifest(self.out_dir, self.kind, final)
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


def file_sha256(path: Path) -> str | None:
    import hashlib

    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except OSError:
        return None


def config_sha256(cfg) -> str:
    """The SHA-256 of a config's settings, but for the cores it may use (mapping.threads, LIO-SAM's
    numberOfCores), on which no result depends."""
    import hashlib

    settings = cfg.model_dump(mode="json")
    settings.get("mapping", {}).pop("threads", None)
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode("utf-8")).hexdigest()


def run_inputs(bag, cfg, gt=None, start_s: float | None = None, duration_s: float | None = None) -> dict:
    """What a run was made from, as report.json's "input": the bag (absolute path and size),
    the config as given (``config_sha256``), the ground truth and the window. ``lio batch`` keeps a
    complete run only when all of them are the same as the call's."""
    bag = Path(bag).absolute()
    parts = [bag] if bag.is_file() else sorted(p for p in bag.rglob("*") if p.is_file()) if bag.is_dir() else []
    return {
        "bag": str(bag),
        "bag_bytes": int(sum(p.stat().st_size for p in parts)),
        "config_sha256": config_sha256(cfg),
        "gt": str(Path(gt).absolute()) if gt is not None else None,
        "gt_sha256": file_sha256(Path(gt)) if gt is not None else None,
        "start_s": start_s,
        "duration_s": duration_s,
    }
