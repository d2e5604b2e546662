"""Input and output (never PyMC, PyTensor or nutpie).

Datasets (:mod:`.datasets`), model specs (:mod:`.spec`), result files
(:mod:`.results`), the shipped specs and data (:mod:`.resources`), atomic writes.
"""
