"""Offline tools over recordings and checkpoints: replay, learn, evaluate, curves, reproduce, plots."""
