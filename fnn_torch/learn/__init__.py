"""Learning: training through the simulation (stage 1 FF-NN, stage 2 closed loop), logs, identification.
"""
