"""The pymunk 2D stand-in for the wedge-slider crawler (imports nothing of ours)."""
