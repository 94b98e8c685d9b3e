"""Bench groups that measure the product on simulated scenes (rendered depth, simulated flights).

They live in sim/ because they need the simulator; `companiond bench` loads them by name
(companiond/bench/__init__.py, GROUPS) and only for that subcommand, so the daemon never does.
"""
