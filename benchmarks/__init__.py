"""Accuracy and speed benchmarks; each writes JSON and a Markdown table to benchmarks/results/."""
