"""Reading a result (never PyMC, PyTensor or nutpie).

Derived fields (:mod:`.derived`), summaries and identifiability (:mod:`.summary`),
shape versus material (:mod:`.compare`), the model-free kinematic analyses
(:mod:`.kinematics`) with the stress and packing fits they divide by (:mod:`.stress_fit`)
and their parametric bootstrap (:mod:`.bootstrap`).
"""
