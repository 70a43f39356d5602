"""loop: find revisits (LIO-SAM's radius search, Scan Context), verify them by ICP, and turn
them into loop constraints (lio.loop.closure).
"""
