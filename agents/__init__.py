"""The behaviours of the paper, one process each (DESIGN section 3)."""
