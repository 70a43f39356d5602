"""The ``lio`` command and its subcommands (run, info, simulate, demo, loops, eval, plot,
view, config, tune, batch), with their input checks.
"""
