"""Who runs when on the two cores: the scheduler between the vision worker and a turn, and the worker thread."""
