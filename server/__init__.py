"""server subpackage of ugotme."""
