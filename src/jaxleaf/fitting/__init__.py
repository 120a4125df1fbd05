"""Fitting model parameters to data (the layer being split into modules)."""
