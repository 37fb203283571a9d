"""reach2d: an example qwc benchmark plugin (see plugin.py)."""
