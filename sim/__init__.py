"""The simulated pack: a richer cell than the estimator's model, sensors, drive profiles."""
