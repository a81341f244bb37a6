"""Evaluation: task sets, rollouts, per-task metrics, the optimality bound, figures and reports."""
