"""Test-suite settings.

Hypothesis' per-example deadline is off for the whole suite: the properties here are about values, not
speed (speed is measured by the scripts in bench/), and on a shared 2-core machine a slow example is load,
not a bug. Each property keeps its own ``max_examples``.
"""

from hypothesis import settings

settings.register_profile("companion", deadline=None)
settings.load_profile("companion")
