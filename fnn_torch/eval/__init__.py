"""Evaluation: the task (scenarios, homes, limits), metrics, the optimal input, statistics, claims, figures, reports.
"""
