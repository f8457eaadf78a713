"""GTSAM building blocks: depth-variable parameterisations, Stage I/II factors, pose priors, solve loop.

Installed as ``mg_factor.factors``.

* ``robust``: Huber kernel identical to ``gtsam.noiseModel.mEstimator.Huber`` (and the GTSAM model for it).
* ``consistency``: Stage I / Stage II residuals with analytic Jacobians, in bulk (numpy) and as
  ``gtsam.CustomFactor`` (module-level error functions).
* ``variables``: correspondence deduplication, per-pixel and superpixel depth variables.
* ``linear``: bulk Gauss-Newton system -> GTSAM HessianFactors -> GTSAM elimination.
* ``solver``: the two-stage Levenberg-Marquardt refinement engine used by ``mg_factor.refine``.
* ``fixtures``: tiny exact-geometry scenes (planes seen by a few cameras) for tests and benchmarks.
"""
