"""Application layer: the commands' orchestration (reconstruct, evaluate, compare-colmap, ...).

Modules here sit above the pipeline: they load captures, run front ends and ``mg_factor.pipeline``, score the
results with ``mg_factor.evaluation`` and write report folders. Nothing below (pipeline, stages, evaluation
metrics) imports from here.
"""
