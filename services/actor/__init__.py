"""The actor: a thin process around its pure credit state."""
