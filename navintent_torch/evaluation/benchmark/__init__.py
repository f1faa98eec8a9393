"""The standard ETH/UCY benchmark, as published (Social-GAN / Trajectron++ splits and metrics).

* :mod:`.protocol`: the scenes, their scored and training files, and the windows cut from the
  raw annotations (every pedestrian in 20 consecutive annotated frames, stride one frame).
* :mod:`.runner`: the methods (``pf``, ``cv``) and the scores of a chunk of windows.
* :mod:`.sharding`: in-process, or over a ``dask.distributed`` cluster.
* :mod:`.report`: ``benchmark.json``, ``benchmark.md`` with the published rows, figures.

The command's body (``--model``, the fits per scene, the run) is
:func:`navintent_torch.workflows.benchmark.run_benchmark`, above the ``learn`` layer it fits with.

The metrics themselves (best-of-N, Trajectron++'s KDE-NLL, the KDE's highest-density region)
are in :mod:`navintent_torch.evaluation.sample_metrics`.
"""

from .protocol import SCENES, TRAINING_ONLY, BenchmarkProtocol, Windows, make_windows, plan_scenes
from .runner import METHODS, BenchmarkConfig, SceneContext, fit_cv_spread, score_chunk

__all__ = [
    "SCENES",
    "TRAINING_ONLY",
    "BenchmarkProtocol",
    "Windows",
    "make_windows",
    "plan_scenes",
    "METHODS",
    "BenchmarkConfig",
    "SceneContext",
    "fit_cv_spread",
    "score_chunk",
]
