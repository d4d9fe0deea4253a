"""CLEAR Study science core: tasks, teachers, learners, CLEAR, experiments.

This package never imports :mod:`app`.
"""

__version__ = "0.1.0"
