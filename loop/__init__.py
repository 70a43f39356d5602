"""loop: find revisits (LIO-SAM's radius search, Scan Context), verify them by ICP, and turn
them into loop constraints (lio.loop.closure).

Installed as ``lio.loop`` (pyproject.toml maps this folder into the ``lio`` package; import it
by that name).
"""
