"""The DECAMP model as of commit adb1424 (``decamp/model/{layers,embedders,encoder,pretrain,
forecast}.py``), frozen: the reference implementation that tests/test_model_equivalence.py
holds the operator-count rewrite of ``decamp.model`` to (the same function of the same
parameters). Only its imports changed (to each other). Never edit it to follow decamp."""
