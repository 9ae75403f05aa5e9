"""bench subpackage of ugotme."""
