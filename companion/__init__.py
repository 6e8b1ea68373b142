"""Adaptive flight control for multirotors with uncertain dynamics: the companion side.

The pure core (``dynamic_matrix``, ``adaptive``, ``lateral``, ``estimator``, ``flight``) has no
I/O; the service, link and telemetry modules are the shell around it.

Importing the package before numpy limits the BLAS to one thread (unless the environment says
otherwise): the control loop's matrices are small, and the worker threads of a threaded BLAS
keep spinning for a while after each large call (a minimum-snap solve of a trajectory command),
on the cores the loop and the autopilot link need.
"""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

__version__ = "0.1.0"
