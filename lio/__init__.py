"""lio: offline LiDAR-inertial SLAM in the style of LIO-SAM.

from lio import Pipeline, load_config
cfg, _ = load_config("configs/sim.yaml")
result = Pipeline(cfg).run("sim.bag", "out")
result.poses          # (N, 4, 4) T_map_lidar at each mapped scan's header stamp
result.global_map     # (xyz, intensity) of the optimised map, built on access; also corner_map, surf_map
"""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["Pipeline", "RunResult", "Config", "load_config", "LioError", "batch", "tune"]


def __getattr__(name: str):
    # Lazy, so `lio --help` and `lio config show` start fast.
    if name in ("Pipeline", "RunResult"):
        from lio import pipeline

        return getattr(pipeline, name)
    if name in ("Config", "load_config"):
        from lio import config

        return getattr(config, name)
    if name == "batch":  # lio batch; the module is lio.commands.batch
        from lio.commands.batch import batch

        return batch
    if name == "tune":  # lio tune; the module is lio.commands.tune
        from lio.commands.tune import tune

        return tune
    if name == "LioError":
        from lio.errors import LioError

        return LioError
    raise AttributeError(f"module 'lio' has no attribute {name!r}")
