"""Fitting Kelvin/Maxwell parameters to measured creep curves (closed form and through the DEM)."""
