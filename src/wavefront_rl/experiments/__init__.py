"""Runs on disk: configurations, training runs, checkpoints, trained policies and evaluation."""
