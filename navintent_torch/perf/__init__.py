"""Performance benchmark (``navintent perf --out FILE.json``): filter throughput against a simple
reference path, one person's latency, BF cost, peak memory, scaling and the TTR look-up bound.

* :mod:`.settings`: :class:`PerfConfig` (sizes), the :data:`FULL` and :data:`QUICK` runs and
  the :data:`TARGETS`;
* :mod:`.workload`: the synthetic workload and the timed cases (and the peak-memory child process);
* :mod:`.runner`: :func:`run_perf`, the plot and :func:`summary`.
"""

from .runner import run_perf, summary
from .settings import FULL, QUICK, TARGETS, PerfConfig

__all__ = ["PerfConfig", "FULL", "QUICK", "TARGETS", "run_perf", "summary"]
