"""Runs: reading run folders back, evaluating and rendering their policies' episodes, plotting their learning curves."""
