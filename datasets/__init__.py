"""Synthetic tabletop scenes, GraspNet-1Billion and RGB-D sequence loaders, view sampling.

Installed as ``mg_factor.datasets`` (never as a top-level ``datasets``)."""
