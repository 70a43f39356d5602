"""What a run leaves: the result and its files (PCD, TUM, KITTI, g2o, report), the folder rules
that keep a user's files safe, plots, georeferencing and the accuracy metrics.
"""
