"""Occupancy grids: rays into hit/visit counts, and the ROS map_server files (map.pgm, map.yaml).

The cell model is GMapping's: every beam visits the cells it crosses, and its endpoint cell
counts a hit and accumulates the endpoint's position (the cell's mean hit point). A cell is
occupied when hits / visits exceeds ``occ_thresh`` (GMapping's 0.25), free below it, and
unknown when no beam crossed it. Grid row 0 is the lowest y; the PGM's row 0 is the top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from lio.runtime.jit import njit

OCCUPIED, FREE, UNKNOWN = 100, 0, -1
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205  # what map_saver writes
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196  # map_saver's map.yaml thresholds


@dataclass(frozen=True)
class GridSpec:
    """A grid's placement: ``origin_xy`` is the world position of cell (0, 0)'s lower-left corner."""

    origin_xy: tuple[float, float]
    resolution_m: float
    shape: tuple[int, int]  # (rows along y, columns along x)

    @classmethod
    def around(cls, points_xy: np.ndarray, margin_m: float, resolution_m: float) -> GridSpec:
        """The smallest grid holding ``points_xy`` with ``margin_m`` around them, cell-aligned."""
        lo = np.floor((points_xy.min(axis=0) - margin_m) / resolution_m) * resolution_m
        hi = points_xy.max(axis=0) + margin_m
        cols, rows = (np.ceil((hi - lo) / resolution_m).astype(int) + 1).tolist()
        return cls((float(lo[0]), float(lo[1])), float(resolution_m), (int(rows), int(cols)))

    @property
    def cells(self) -> int:
        return self.shape[0] * self.shape[1]

    def centres_xy(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        r = self.resolution_m
        return np.stack([self.origin_xy[0] + (cols + 0.5) * r, self.origin_xy[1] + (rows + 0.5) * r], axis=-1)


@njit(cache=True, nogil=True)
def beam_room(max_urange, res):
    """How many cells the longest beam ``beam_cells`` traces can visit."""
    return int(max_urange / res * 2.0) + 2


@njit(cache=True, nogil=True)
def beam_cells(px, py, a, r, range_min, max_urange, ox, oy, res, rows, cols, buf):
    """The cells one beam from (px, py) at angle ``a`` with range ``r`` visits, in order, into
    ``buf`` (2, n) as (row, col). Returns how many, and whether the last one is its hit cell.
    Cells outside the grid are left out; a ray cut at ``max_urange`` leaves its end cell
    alone, as GMapping's registerScan does."""
    if not (r > range_min):  # NaN, -inf, dropouts (0) and returns closer than range_min
        return 0, False
    hit = r < max_urange  # +inf: no return within range, the whole ray is free
    rr = r if hit else max_urange
    fx0, fy0 = (px - ox) / res, (py - oy) / res
    fx1, fy1 = (px + rr * math.cos(a) - ox) / res, (py + rr * math.sin(a) - oy) / res
    end_c, end_r = int(math.floor(fx1)), int(math.floor(fy1))
    n = int(rr / res * 2.0) + 1
    m, last = 0, -1
    for k in range(n):
        t = k / n
        c = int(math.floor(fx0 + t * (fx1 - fx0)))
        rw = int(math.floor(fy0 + t * (fy1 - fy0)))
        if c == end_c and rw == end_r:
            break
        if c < 0 or rw < 0 or c >= cols or rw >= rows:
            continue
        idx = rw * cols + c
        if idx == last:
            continue
        last = idx
        buf[0, m], buf[1, m] = rw, c
        m += 1
    if hit and 0 <= end_c < cols and 0 <= end_r < rows and end_r * cols + end_c != last:
        buf[0, m], buf[1, m] = end_r, end_c
        return m + 1, True
    return m, False


@njit(cache=True, nogil=True)
def _cast(hits, visits, sum_x, sum_y, ox, oy, res, px, py, yaw, angles, ranges, range_min, max_urange):
    """One scan from the laser pose (px, py, yaw) into one grid's counts."""
    rows, cols = hits.shape
    buf = np.empty((2, beam_room(max_urange, res)), dtype=np.int64)
    for b in range(ranges.shape[0]):
        a = yaw + angles[b]
        m, hit = beam_cells(px, py, a, ranges[b], range_min, max_urange, ox, oy, res, rows, cols, buf)
        for i in range(m):
            visits[buf[0, i], buf[1, i]] += 1
        if hit:
            rw, c = buf[0, m - 1], buf[1, m - 1]
            hits[rw, c] += 1
            sum_x[rw, c] += px + ranges[b] * math.cos(a)
            sum_y[rw, c] += py + ranges[b] * math.sin(a)


@njit(cache=True, nogil=True)
def integrate_scans(hits, visits, sum_x, sum_y, ox, oy, res, T_map_laser, angles, ranges, range_min, max_urange):
    """Scans (S, B) taken at laser poses (S, 3) into one grid."""
    for s in range(ranges.shape[0]):
        _cast(
            hits,
            visits,
            sum_x,
            sum_y,
            ox,
            oy,
            res,
            T_map_laser[s, 0],
            T_map_laser[s, 1],
            T_map_laser[s, 2],
            angles[s],
            ranges[s],
            range_min[s],
            max_urange,
        )


class CountGrid:
    """Hit and visit counts of one grid, with the mean hit point of every cell."""

    def __init__(self, spec: GridSpec):
        self.spec = spec
        self.hits = np.zeros(spec.shape, dtype=np.int32)
        self.visits = np.zeros(spec.shape, dtype=np.int32)
        self.sum_x = np.zeros(spec.shape, dtype=np.float64)
        self.sum_y = np.zeros(spec.shape, dtype=np.float64)

    def add_scans(self, T_map_laser, angles, ranges, range_min, max_urange: float) -> None:
        ox, oy = self.spec.origin_xy
        integrate_scans(
            self.hits,
            self.visits,
            self.sum_x,
            self.sum_y,
            ox,
            oy,
            self.spec.resolution_m,
            np.ascontiguousarray(T_map_laser, dtype=np.float64),
            np.ascontiguousarray(angles, dtype=np.float64),
            np.ascontiguousarray(ranges, dtype=np.float32),
            np.asarray(range_min, dtype=np.float64),
            float(max_urange),
        )

    def occupancy(self, occ_thresh: float) -> np.ndarray:
        return occupancy(self.hits, self.visits, occ_thresh)


def occupancy(hits: np.ndarray, visits: np.ndarray, occ_thresh: float) -> np.ndarray:
    """int8 grid: OCCUPIED where hits/visits > occ_thresh, FREE where visited below it, UNKNOWN elsewhere."""
    grid = np.full(hits.shape, UNKNOWN, dtype=np.int8)
    seen = visits > 0
    grid[seen] = FREE
    grid[seen & (hits > occ_thresh * visits)] = OCCUPIED
    return grid


def crop(grid: np.ndarray, spec: GridSpec, pad_cells: int = 2) -> tuple[np.ndarray, GridSpec]:
    """The grid cut to its known cells (plus ``pad_cells``), with the matching spec."""
    known_r, known_c = np.nonzero(grid != UNKNOWN)
    if len(known_r) == 0:
        return grid, spec
    r0, r1 = max(known_r.min() - pad_cells, 0), min(known_r.max() + pad_cells + 1, grid.shape[0])
    c0, c1 = max(known_c.min() - pad_cells, 0), min(known_c.max() + pad_cells + 1, grid.shape[1])
    res = spec.resolution_m
    cut = GridSpec((spec.origin_xy[0] + c0 * res, spec.origin_xy[1] + r0 * res), res, (int(r1 - r0), int(c1 - c0)))
    return grid[r0:r1, c0:c1], cut


def write_map(yaml_path: Path, grid: np.ndarray, spec: GridSpec) -> tuple[Path, Path]:
    """map.pgm and map.yaml as ROS map_server / nav2 map_saver write them (trinary)."""
    from PIL import Image

    yaml_path = Path(yaml_path)
    pgm_path = yaml_path.with_suffix(".pgm")
    image = np.full(grid.shape, PGM_UNKNOWN, dtype=np.uint8)
    image[grid == FREE] = PGM_FREE
    image[grid == OCCUPIED] = PGM_OCCUPIED
    Image.fromarray(np.ascontiguousarray(image[::-1]), mode="L").save(pgm_path)
    meta = {
        "image": pgm_path.name,
        "mode": "trinary",
        "resolution": float(spec.resolution_m),
        "origin": [float(spec.origin_xy[0]), float(spec.origin_xy[1]), 0.0],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
    }
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
    return pgm_path, yaml_path


MAX_MAP_CELLS = 400_000_000  # 20 km x 20 km at 1 m, or 1 km x 1 km at 5 cm


def read_map(yaml_path: Path) -> tuple[np.ndarray, GridSpec]:
    """A map.yaml and its image read the way map_server reads them: int8 grid (row 0 lowest y)
    of OCCUPIED / FREE / UNKNOWN, and its spec. The origin's yaw must be 0. Every field is
    checked: ValueError with one line naming the file and the field."""
    import warnings

    from PIL import Image

    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError, RecursionError) as exc:
        raise ValueError(f"{yaml_path}: not a readable YAML file ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("image"), str):
        raise ValueError(f"{yaml_path}: no 'image' entry (a map_server map.yaml names its image)")

    def number(key: str, lo: float, hi: float, default=None) -> float:
        value = meta.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (lo <= value <= hi):
            raise ValueError(f"{yaml_path}: '{key}' must be a number in [{lo:g}, {hi:g}], got {value!r:.40}")
        return float(value)

    resolution = number("resolution", 1e-4, 100.0)
    if resolution <= 0:
        raise ValueError(f"{yaml_path}: 'resolution' must be above 0")
    occupied, free = number("occupied_thresh", 0.0, 1.0), number("free_thresh", 0.0, 1.0)
    negate = number("negate", 0, 1, default=0)
    origin = meta.get("origin")
    if not (isinstance(origin, list) and len(origin) == 3 and all(isinstance(v, (int, float)) for v in origin)):
        raise ValueError(f"{yaml_path}: 'origin' must be [x, y, yaw], got {origin!r:.60}")
    if not all(math.isfinite(v) and abs(v) < 1e7 for v in origin):
        raise ValueError(f"{yaml_path}: 'origin' must be finite metres (below 1e7), got {origin!r:.60}")
    if float(origin[2]) != 0.0:
        raise ValueError(f"{yaml_path}: a rotated origin (yaw {origin[2]}) is not supported")
    image_path = Path(meta["image"])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(image_path) as im:
                w, h = im.size
                if w * h > MAX_MAP_CELLS:
                    raise ValueError(f"{image_path}: {w} x {h} cells is more than a map ({MAX_MAP_CELLS:.0e} at most)")
                pixels = np.asarray(im.convert("L"), dtype=np.float64)
    except ValueError:
        raise
    except (OSError, SyntaxError, Image.DecompressionBombError) as exc:  # PIL: truncated, unknown format, bomb
        raise ValueError(f"{image_path}: not a readable map image ({type(exc).__name__})") from None
    p_occ = pixels / 255.0 if int(negate) else (255.0 - pixels) / 255.0
    grid = np.full(pixels.shape, UNKNOWN, dtype=np.int8)
    grid[p_occ > occupied] = OCCUPIED
    grid[p_occ < free] = FREE
    spec = GridSpec((float(origin[0]), float(origin[1])), resolution, tuple(pixels.shape))
    return grid[::-1].copy(), spec


def occupied_xy(grid: np.ndarray, spec: GridSpec) -> np.ndarray:
    """World positions (N, 2) of the occupied cells' centres."""
    rows, cols = np.nonzero(grid == OCCUPIED)
    return spec.centres_xy(rows, cols)


def map_agreement(est_xy: np.ndarray, true_xy: np.ndarray, tolerance_m: float) -> dict:
    """Occupied-cell precision, recall and F1: an estimated occupied cell is right when a true
    one lies within ``tolerance_m`` of it along each axis (the 8 neighbours of a cell for a
    tolerance of one cell, whatever the two grids' offsets), and a true one is found when an
    estimated one does."""
    from scipy.spatial import cKDTree

    if len(est_xy) == 0 or len(true_xy) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0, "tolerance_m": tolerance_m}
    tol = tolerance_m * (1.0 + 1e-6)  # a neighbouring cell's centre is exactly one resolution away
    d_est, _ = cKDTree(true_xy).query(est_xy, p=np.inf, distance_upper_bound=tol)
    d_true, _ = cKDTree(est_xy).query(true_xy, p=np.inf, distance_upper_bound=tol)
    precision = float(np.mean(np.isfinite(d_est)))
    recall = float(np.mean(np.isfinite(d_true)))
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "tolerance_m": tolerance_m,
        "distance": "largest of |dx|, |dy| between cell centres",
        "est_occupied": int(len(est_xy)),
        "true_occupied": int(len(true_xy)),
    }
