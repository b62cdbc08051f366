"""Deprecated: moved to ``fnn_torch.model.actuators``; this path works for one release (0.1.x) and then goes."""

from ._moved import moved

moved(__name__, "fnn_torch.model.actuators")
