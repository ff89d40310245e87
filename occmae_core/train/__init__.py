"""Pretraining: streaming data and the training loop."""
