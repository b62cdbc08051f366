"""Deprecated: moved to ``fnn_torch.run.stages``; this path works for one release (0.1.x) and then goes."""

from ._moved import moved

moved(__name__, "fnn_torch.run.stages")
