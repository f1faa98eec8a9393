"""navintent_torch: probabilistic human navigational intent prediction.

A person is an extended Dubins car ``z = (x, y, theta, v)`` walking to an
unknown goal pose with unknown optimality ``beta`` and farsightedness
``gamma``; their controls follow a Boltzmann policy over a Time-To-Reach (TTR)
based action value. See README.md for the API tour.
"""

from .data.synthetic import SyntheticBatch, make_dataset, random_scenarios, simulate
from .inference.belief import Belief
from .inference.filter import FilterConfig, FilterRun, IntentFilter, run_filter
from .inference.human_model import ForecastConfig, HumanModel
from .inference.predict import occupancy_grid, predict_bf, predict_pf
from .inference.predictions import GaussianPrediction, GridPrediction, ParticlePrediction
from .inference.rng import TrajectoryRNG
from .model.dynamics import A_MAX, DEFAULT_H, OMEGA_MAX, V_MAX, ControlSet, default_controls, step, wrap_angle
from .model.policy import BoltzmannPolicy
from .model.ttr import SMALL_SETTINGS, TTRTable, load_or_build
from .model.ttr_solver import TTRConfig, solve_ttr
from .model.value import QFunction, discounted_cost, to_goal_frame
from .online.predictor import OnlineConfig, OnlinePrediction, OnlinePredictor
from .utils.checkpoints import CheckpointError

__version__ = "0.1.0"

__all__ = [
    "A_MAX",
    "DEFAULT_H",
    "OMEGA_MAX",
    "V_MAX",
    "ControlSet",
    "default_controls",
    "step",
    "wrap_angle",
    "TTRConfig",
    "solve_ttr",
    "TTRTable",
    "load_or_build",
    "SMALL_SETTINGS",
    "CheckpointError",
    "QFunction",
    "discounted_cost",
    "to_goal_frame",
    "BoltzmannPolicy",
    "Belief",
    "FilterConfig",
    "FilterRun",
    "IntentFilter",
    "TrajectoryRNG",
    "run_filter",
    "HumanModel",
    "ForecastConfig",
    "predict_pf",
    "predict_bf",
    "occupancy_grid",
    "ParticlePrediction",
    "GaussianPrediction",
    "GridPrediction",
    "SyntheticBatch",
    "simulate",
    "random_scenarios",
    "make_dataset",
    "OnlinePredictor",
    "OnlineConfig",
    "OnlinePrediction",
]
