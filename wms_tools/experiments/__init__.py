"""Experiments: the paper's reproduction, its figures and report, the exact optimum beside PPO."""
