"""The search space of ``lio tune``: config keys with ranges, checked before any trial, and
configs made from a trial's values (native YAML and LIO-SAM's params.yaml)."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from lio.config import LIOSAM_KEYS, Config
from lio.errors import ConfigError

# The parameters README and docs/TUNING.md call worth tuning, with ranges around LIO-SAM's defaults.
DEFAULT_SPACE: dict[str, dict] = {
    "mapping.keyframe_dist_m": {"low": 0.3, "high": 2.0},
    "mapping.keyframe_angle_rad": {"low": 0.1, "high": 0.5},
    "mapping.keyframe_search_radius_m": {"low": 20.0, "high": 80.0},
    "mapping.keyframe_density_m": {"low": 0.5, "high": 4.0},
    "mapping.corner_leaf_m": {"low": 0.1, "high": 0.4},
    "mapping.surf_leaf_m": {"low": 0.2, "high": 0.8},
    "features.edge_threshold": {"low": 0.5, "high": 2.0},
    "features.surf_threshold": {"low": 0.05, "high": 0.3},
    "loop.search_radius_m": {"low": 5.0, "high": 25.0},
    "loop.fitness_score": {"low": 0.1, "high": 0.6},
    "imu.acc_noise": {"low": 1e-3, "high": 1e-1, "log": True},
    "imu.gyr_noise": {"low": 1e-4, "high": 1e-2, "log": True},
}
# The same for the 2D methods (LaserScan bags and CARMEN logs), by slam2d.method.
DEFAULT_SPACE_2D: dict[str, dict[str, dict]] = {
    "graphslam": {
        "slam2d.keyframe_dist_m": {"low": 0.15, "high": 0.6},
        "slam2d.match_max_dist_m": {"low": 0.1, "high": 0.6},
        "slam2d.match_odom_sigma_m": {"low": 0.0025, "high": 0.03},
        "slam2d.local_map_keyframes": {"low": 4, "high": 30},
        "slam2d.loop_search_radius_m": {"low": 1.0, "high": 6.0},
        "slam2d.loop_max_rmse_m": {"low": 0.03, "high": 0.15},
        "slam2d.loop_min_overlap": {"low": 0.4, "high": 0.9},
    },
    "gmapping": {
        "slam2d.sigma": {"low": 0.02, "high": 0.2},
        "slam2d.lsigma": {"low": 0.03, "high": 0.2},
        "slam2d.srr": {"low": 0.01, "high": 0.3},
        "slam2d.srt": {"low": 0.02, "high": 0.4},
        "slam2d.str": {"low": 0.01, "high": 0.3},
        "slam2d.stt": {"low": 0.02, "high": 0.4},
        "slam2d.linearUpdate": {"low": 0.1, "high": 1.0},
    },
}
MAX_SPACE_BYTES = 1 << 20


def default_space(kind: str = "3d", method: str = "graphslam") -> list[Param]:
    """The space searched without --space: DEFAULT_SPACE for 3D bags, DEFAULT_SPACE_2D[method] for 2D."""
    return parse_space(DEFAULT_SPACE if kind == "3d" else DEFAULT_SPACE_2D[method])


@dataclass(frozen=True)
class Param:
    key: str  # native "section.field"
    low: float
    high: float
    log: bool
    integer: bool


def _native_key(key: str) -> str:
    """A native ``section.field`` or LIO-SAM's name (``surroundingkeyframeAddingDistThreshold``)."""
    if key in LIOSAM_KEYS and LIOSAM_KEYS[key] is not None:
        return ".".join(LIOSAM_KEYS[key])
    return key


def _number(key: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"search space: '{key}' {name} must be a number, got {value!r:.60}")
    return float(value)


def parse_space(space) -> list[Param]:
    """The search space, checked before any trial: every key a numeric config value, every
    range non-empty (an integer key's range holds a whole number), ``log`` a YAML boolean.
    Values: ``[low, high]`` or ``{low, high, log}``."""
    if not isinstance(space, dict) or not space:
        raise ConfigError("the search space is empty: give config keys with [low, high] ranges")
    fields = {f"{s}.{k}": f for s, sec in Config.model_fields.items() for k, f in sec.annotation.model_fields.items()}
    params = []
    seen: dict[str, str] = {}
    for key, spec in space.items():
        native = _native_key(str(key))
        if native in seen:
            raise ConfigError(
                f"search space: '{key}' and '{seen[native]}' are the same config key ({native}); keep one"
            )
        seen[native] = str(key)
        if native not in fields:
            close = difflib.get_close_matches(native, list(fields) + list(LIOSAM_KEYS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"search space: unknown config key '{key}'{hint}")
        annotation = fields[native].annotation
        if annotation not in (int, float):
            raise ConfigError(f"search space: '{key}' is not a number ({annotation}); only numeric keys can be tuned")
        if isinstance(spec, (list, tuple)) and len(spec) == 2:
            spec = {"low": spec[0], "high": spec[1]}
        if not isinstance(spec, dict) or not {"low", "high"} <= set(spec):
            raise ConfigError(f"search space: '{key}' needs [low, high] or {{low: .., high: ..}}, got {spec!r:.80}")
        unknown = set(spec) - {"low", "high", "log"}
        if unknown:
            raise ConfigError(f"search space: '{key}' has unknown fields {sorted(map(str, unknown))} (low, high, log)")
        low, high = _number(key, "low", spec["low"]), _number(key, "high", spec["high"])
        log = spec.get("log", False)
        if not isinstance(log, bool):  # 'no' in quotes is a string, and bool('no') is True
            raise ConfigError(f"search space: '{key}' log must be true or false (unquoted), got {log!r:.40}")
        if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
            raise ConfigError(f"search space: '{key}' has an empty range [{low:g}, {high:g}]: low must be below high")
        if log and low <= 0:
            raise ConfigError(f"search space: '{key}' is log-scaled, so low must be above 0, got {low:g}")
        if annotation is int and math.ceil(low) > math.floor(high):
            raise ConfigError(
                f"search space: '{key}' takes whole numbers, and [{low:g}, {high:g}] holds none: widen the range"
            )
        params.append(Param(native, low, high, log, annotation is int))
    return params


def load_space(path: Path | None) -> list[Param] | None:
    """The space of a --space file; None without one (the bags' kind then picks ``default_space``)."""
    if path is None:
        return None
    path = Path(path)
    try:
        if path.exists() and not path.is_file() and not path.is_dir():
            raise ConfigError(f"--space {path} is not a regular file; give a YAML file")
        if path.is_dir():
            raise ConfigError(f"--space {path} is a folder; give a YAML file of config keys with [low, high]")
        if path.stat().st_size > MAX_SPACE_BYTES:
            raise ConfigError(f"--space {path} is {path.stat().st_size} bytes: not a search space")
        text = path.read_bytes().decode("utf-8")
        if "\x00" in text:
            raise UnicodeDecodeError("utf-8", b"", 0, 1, "a NUL byte")
        return parse_space(yaml.safe_load(text))
    except UnicodeDecodeError:
        raise ConfigError(f"--space {path} is not a text file (not UTF-8): give a YAML file") from None
    except (OSError, yaml.YAMLError, RecursionError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        raise ConfigError(f"--space {path}: not readable as YAML ({why})") from None


def suggest(trial, params: list[Param]) -> dict[str, float]:
    values = {}
    for p in params:
        if p.integer:
            values[p.key] = trial.suggest_int(p.key, int(math.ceil(p.low)), int(math.floor(p.high)), log=p.log)
        else:
            values[p.key] = trial.suggest_float(p.key, p.low, p.high, log=p.log)
    return values


def apply(cfg: Config, values: dict[str, float]) -> Config:
    """A copy of ``cfg`` with the values set (each checked as the config loader does)."""
    out = cfg.model_copy(deep=True)
    for key, value in values.items():
        section, name = key.split(".")
        setattr(getattr(out, section), name, value)
    return out


def value_of(cfg: Config, key: str) -> float:
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def clip(p: Param, value: float) -> float:
    """``value`` within the range; an integer key's to the nearest whole number inside it."""
    if p.integer:
        return int(min(max(round(value), math.ceil(p.low)), math.floor(p.high)))
    return min(max(value, p.low), p.high)


def to_liosam_params(cfg: Config) -> str:
    """The config as LIO-SAM's params.yaml (``lio_sam:`` block): every key LIO-SAM has."""
    params = {}
    for liosam_key, target in LIOSAM_KEYS.items():
        if target is None:
            continue
        value = getattr(getattr(cfg, target[0]), target[1])
        params[liosam_key] = list(value) if isinstance(value, tuple) else value
    return yaml.safe_dump({"lio_sam": params}, sort_keys=False)
