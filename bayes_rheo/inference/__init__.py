"""Inference (the only layer that imports PyMC, PyTensor or nutpie).

The kernel as a PyTensor Op (:mod:`.ops`), the PyMC model of a resolved problem
(:mod:`.model`), the draws added after sampling (:mod:`.derived_draws`) and the fit
pipeline (:mod:`.fit`, :mod:`.progress`). The reference PyTensor forward graph the
kernel is tested against lives with the tests (``tests/reference``).
"""
