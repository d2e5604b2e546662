"""bayes_rheo: Bayesian inference of the nonlocal rheology of dense granular flows."""

__version__ = "0.1.0"
