"""Online use: the streaming multi-person predictor and the replay of recorded data through it.

* :mod:`.predictor`: :class:`OnlinePredictor` (detections in, per-person forecasts out),
  :class:`OnlineConfig`, :class:`OnlinePrediction`;
* :mod:`.tracker`: the streaming front end (per-person causal Kalman filters resampled onto the
  model's step, the loaders' filter, heading and controls);
* :mod:`.crowd`: a synthetic crowd of people coming and going (detections for examples, tests and
  the benchmark);
* :mod:`.replay`: ``navintent replay``: a recorded file streamed frame by frame, drawn as an animation.
"""

from .crowd import synthetic_crowd
from .predictor import OnlineConfig, OnlinePrediction, OnlinePredictor
from .tracker import StreamingTracker, TrackerConfig

__all__ = [
    "OnlinePredictor",
    "OnlineConfig",
    "OnlinePrediction",
    "StreamingTracker",
    "TrackerConfig",
    "synthetic_crowd",
]
