"""Scores and the paper's tables and figures: metrics with episode-bootstrap intervals,
the report, the bar charts."""
