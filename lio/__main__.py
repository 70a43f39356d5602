"""``python -m lio``: the ``lio`` command."""

from lio.runtime.signals import entry

entry()
