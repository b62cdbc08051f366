"""The simulated loop: the plant (true arm + friction + disturbance), references, integrators, the rollout.

Imports ``model`` only; ``rollout`` takes any controller object and imports none.
"""
