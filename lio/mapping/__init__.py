"""LIO-SAM's mapOptimization node: keyframes and the local map, scan-to-map registration,
the iSAM2 pose graph, and LiDAR-only alignment when scans are far apart.
"""
