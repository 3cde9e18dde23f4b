"""Evaluation: the loop (evaluate), exports' forward (inference), metrics, result rows, uncertainty, analysis,
plotting and drawing. May import core, data, nn."""
