"""Inference (the only layer that imports PyMC, PyTensor or nutpie).

The kernel as a PyTensor Op (:mod:`.ops`), the reference PyTensor forward graph
(:mod:`.graph`), the PyMC model (:mod:`.model`) and the fit pipeline (:mod:`.fit`,
:mod:`.progress`).
"""
