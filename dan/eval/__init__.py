"""dan.eval (see README: Layout)."""
