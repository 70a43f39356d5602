"""loop: find revisits (LIO-SAM's radius search, Scan Context) and verify them by ICP."""
from lio.loop.detector import LoopCandidate, LoopDetector, LoopRecord
from lio.loop.icp import (
    LoopVerification,
    build_submap,
    loop_noise_sigmas,
    relative_loop_pose,
    scan_context_initial_correction,
    verify_loop,
)
from lio.loop.radius import radius_candidates
from lio.loop.scan_context import (
    Candidate,
    ScanContextDatabase,
    make_scan_context,
    ring_key,
    scan_context_distance,
    sector_key,
    shift_to_yaw,
)

__all__ = [
    "Candidate", "LoopCandidate", "LoopDetector", "LoopRecord", "LoopVerification", "ScanContextDatabase",
    "build_submap", "loop_noise_sigmas", "make_scan_context", "radius_candidates", "relative_loop_pose",
    "ring_key", "scan_context_distance", "scan_context_initial_correction", "sector_key", "shift_to_yaw",
    "verify_loop",
]
