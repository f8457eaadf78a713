"""GTSAM building blocks: depth-variable parameterisations, Stage I/II factors, pose priors, solve loop.

Installed as ``mg_factor.factors``."""
