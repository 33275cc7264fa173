"""Diagnostics of trained models: the training gates (`gates`)."""
