"""Figures and views of runs."""
