"""Behaviour cloning: the demo format, collection, the training dataset."""
