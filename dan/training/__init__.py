"""dan.training (see README: Layout)."""
