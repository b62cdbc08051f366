"""The controllers: FF-NN, FN-GS, the proposed controller, the baselines, and the registry that builds them.

Imports ``model`` and ``sim`` (the registry reads a plant's mode and servo); controllers never see the true plant.
"""
