"""Deprecated: moved to ``fnn_torch.run.config`` (the schema) and ``fnn_torch.run.experiment`` (the builders);
this path works for one release (0.1.x) and then goes."""

from ._moved import moved

moved(__name__, "fnn_torch.run.config", "fnn_torch.run.experiment")
