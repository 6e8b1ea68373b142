"""Adaptive flight control for multirotors with uncertain dynamics: the companion side.

The pure core (``dynamic_matrix``, ``adaptive``, ``lateral``, ``estimator``, ``flight``) has no
I/O; the service, link and telemetry modules are the shell around it.
"""

__version__ = "0.1.0"
