"""features: one scan in, deskewed and organised, LOAM corner and surface features out (lio.features).

Pure functions on numpy arrays; imports from lio only the leaf modules (errors, config,
records, geometry).
"""
