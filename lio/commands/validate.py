"""Checks of command-line inputs, in one place: numeric options and the paths a command writes.

Every check raises ``LioError`` (exit code 2) with a message naming the option, the value and
what to give instead, and runs before any output is touched. Values are echoed shortened, so a
hostile input cannot blow up the message.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from lio.errors import ConfigError, LioError, OutputError

MAX_ECHO_CHARS = 60


def shown(value: object) -> str:
    """``repr(value)`` cut to MAX_ECHO_CHARS characters, for error messages."""
    text = repr(value)
    return text if len(text) <= MAX_ECHO_CHARS else text[: MAX_ECHO_CHARS - 3] + "..."


def number(
    name: str,
    value: float | int | None,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    unit: str = "",
    integer: bool = False,
) -> float | int | None:
    """A finite number within [lo, hi] (``lo_open``: lo excluded), or None when not given."""
    if value is None:
        return None
    unit_text = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LioError(f"{name} must be a number{unit_text}, got {shown(value)}")
    if not math.isfinite(value):
        raise LioError(f"{name} must be a finite number{unit_text}, got {value}")
    if integer and int(value) != value:
        raise LioError(f"{name} must be a whole number, got {value}")
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and value > hi
    if below or above:
        low = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
        high = "" if hi is None else f"<= {hi:g}"
        wanted = " and ".join(p for p in (low, high) if p)
        raise LioError(f"{name} must be {wanted}{unit_text}, got {value:g}")
    return int(value) if integer else value


def window(start_s: float | None, duration_s: float | None, bag_duration_s: float | None = None) -> None:
    """``--start`` and ``--duration`` (seconds): finite, start >= 0 and inside the bag, duration > 0."""
    number("--start", start_s, lo=0.0, unit="s")
    number("--duration", duration_s, lo=0.0, lo_open=True, unit="s")
    if bag_duration_s is not None and start_s is not None and start_s >= bag_duration_s:
        raise LioError(
            f"--start {start_s:g} s is at or past the end of the bag ({bag_duration_s:.3f} s long); "
            f"give a start below {bag_duration_s:.3f}"
        )


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def not_an_output(inputs: dict[str, Path | None], out_dir: Path, written: tuple[str, ...]) -> None:
    """Refuse an input that is one of the files a command would write into ``out_dir``.

    ``inputs`` maps an option name (``--gt``) to its path; ``written`` are the names the
    command writes (files or folders) in ``out_dir``. A run would replace such an input with
    its own output (and, for ground truth, then score itself against itself).
    """
    out_dir = Path(out_dir)
    for option, path in inputs.items():
        if path is None:
            continue
        path = Path(path)
        for name in written:
            target = out_dir / name
            if not target.exists():
                continue
            inside = target.is_dir() and not target.is_symlink() and _is_within(path, target)
            if inside or _same_file(path, target):
                label = option if str(path) in option else f"{option} {path}"
                where = f"lies in {target}, this command's own output" if inside else "is this command's own output"
                raise LioError(
                    f"{label} {where}: --overwrite would replace it; copy it out of {out_dir} or choose another --out"
                )


def _is_within(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pdf", ".svg", ".tif", ".tiff", ".webp", ".eps")


def output_file(option: str, path: Path | None, overwrite: bool = False, image: bool = False) -> Path | None:
    """A file a command will write: its folder exists and is writable, and the file is new
    unless ``overwrite``. ``image``: its name ends in a format the plots can be saved as (the
    file written is then exactly this one). Checked before the command computes anything."""
    if path is None:
        return None
    path = Path(path)
    from lio.output.folder import check_path

    check_path(path, option)
    if image and path.suffix.lower() not in IMAGE_SUFFIXES:
        raise OutputError(f"{option} {path}: give an image file name ending in one of {' '.join(IMAGE_SUFFIXES)}")
    if path.is_symlink():  # writing would go to the file it points to, or create one elsewhere
        raise OutputError(
            f"{option} {path} is a link to {os.readlink(path)}; a file is never written through a link, also not "
            "with --overwrite; give a plain file name"
        )
    if path.is_dir():
        raise OutputError(f"{option} {path} is a folder; give a file name")
    if path.exists() and not overwrite:
        raise OutputError(
            f"{option} {path} already exists; choose another file or pass --overwrite "
            "(we never overwrite your files unasked)"
        )
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"{option} {path}: folder {folder} does not exist; create it or choose another path")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(
            f"{option} {path}: folder {folder} is not writable; fix its permissions or choose another path"
        )
    return path


def not_an_input(outputs: dict[str, Path | None], inputs: dict[str, Path | None]) -> None:
    """Refuse an output file that is one of the command's inputs, or another of its outputs:
    an input is never an output, also not with --overwrite."""
    given = [(o, Path(p)) for o, p in outputs.items() if p is not None]
    for k, (option, path) in enumerate(given):
        if not path.exists():
            continue
        for other, source in list(inputs.items()) + given[:k]:
            if source is not None and Path(source).exists() and _same_file(path, Path(source)):
                raise OutputError(
                    f"{option} {path} is {other} {source}: an input is never overwritten, also not with "
                    "--overwrite; choose another file name"
                )
    names = [p.resolve() for _, p in given]
    if len(set(names)) != len(names):
        raise OutputError(f"{' and '.join(o for o, _ in given)} name the same file; give each its own")


# evo associates a ground-truth pose with an estimate within this much (lio.output.evaluation).
GT_MATCH_S = 0.01


def gt_overlaps(gt_stamps_ns, span_s: tuple[float, float], option: str = "--gt", path=None) -> None:
    """The ground truth has poses inside the part of the bag that will be mapped (``span_s``,
    seconds of bag time); otherwise the score the user asked for could not be computed."""
    import numpy as np

    t = np.asarray(gt_stamps_ns, dtype=np.int64) * 1e-9
    lo, hi = span_s
    inside = int(np.count_nonzero((t >= lo - GT_MATCH_S) & (t <= hi + GT_MATCH_S)))
    if inside < 2:
        where = f"{option} {path}" if path is not None else option
        raise LioError(
            f"{where} has {inside} poses inside the mapped part of the bag (ground truth {t[0]:.3f}..{t[-1]:.3f} s, "
            f"bag {lo:.3f}..{hi:.3f} s), so the run could not be scored: give the ground truth of this recording, "
            "in ROS time (seconds), or leave out --gt"
        )


def same_or_within(path: Path, folder: Path) -> bool:
    """``path`` is ``folder`` or lies inside it (resolved, links followed)."""
    return _is_within(Path(path), Path(folder))


def out_not_in_bag(out: Path | None, bag: Path, option: str = "--out") -> None:
    """A result folder is never a ROS2 bag folder or inside one: the results would mix with the
    bag's files (and a later --overwrite could take them for the run's)."""
    if out is not None and Path(bag).is_dir() and same_or_within(Path(out), Path(bag)):
        raise ConfigError(
            f"{option} {out} is the bag folder {bag} or lies inside it; results never go into a bag; choose another "
            f"{option}"
        )


def has_score(report: dict) -> bool:
    """The run's report holds a finite ATE (the score ``--gt`` asked for)."""
    ev = report.get("evaluation")
    ate = ev.get("ate_rmse_m") if isinstance(ev, dict) else None
    return isinstance(ate, (int, float)) and not isinstance(ate, bool) and math.isfinite(ate)
