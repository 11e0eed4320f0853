"""Scores and the paper's tables and figures: metrics with two-level (test episodes x training
seeds) bootstrap intervals,
the report, the bar charts."""
