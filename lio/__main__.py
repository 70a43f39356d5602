"""``python -m lio``: the ``lio`` command."""

from lio.signals import entry

entry()
