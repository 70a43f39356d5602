"""features: one scan in, deskewed and organised, LOAM corner and surface features out.

Installed as ``lio.features`` (pyproject.toml maps this folder into the ``lio`` package; import
it by that name). Pure functions on numpy arrays; imports from lio only the leaf modules
(errors, config, records, geometry).
"""
