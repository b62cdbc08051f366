"""What the scripts share: config, the run directory, checkpoints, serialization, the training stages, export, CLI.

The top of the flow: imports every subpackage, imported by none.
"""
