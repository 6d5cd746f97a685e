"""The command-line apps: ``train``, ``evaluate``, ``predict``, ``params``, ``show``, ``stats``.

Thin Hydra (or argparse) entry points over the library, sharing one start-up routine
(:func:`mtlfw.apps.common.startup`: the built-in registrations, then the plugins). Run them
as ``python -m mtlfw.train``, ``python -m mtlfw.evaluate``, ... They name no task: what a
task reports, its head says.
"""
