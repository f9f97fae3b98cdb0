"""Velocity estimation from sampled configuration measurements (see ``velocity``)."""
from .velocity import (KIND_CHOICES, PARAMS, KalmanState, KalmanVelocity, SavGolState,
                       SavitzkyGolayVelocity, VelocityEstimator, make_velocity_estimator,
                       savgol_weights)

__all__ = ["KIND_CHOICES", "PARAMS", "KalmanState", "KalmanVelocity", "SavGolState",
           "SavitzkyGolayVelocity", "VelocityEstimator", "make_velocity_estimator",
           "savgol_weights"]
