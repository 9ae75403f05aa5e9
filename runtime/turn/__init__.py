"""A turn: the dialogue state, its window, the turn runner, fusion and the expression policy."""
