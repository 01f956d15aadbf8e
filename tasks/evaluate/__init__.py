"""Evaluate: calibrations scored against ground truth with the paper's metrics.

Owns per-camera errors (intrinsics in % of the truth, rotation, position, ground
distances between road markers), their summaries and Markdown tables, and the
site model's figures against the synthetic world's truth.
"""
