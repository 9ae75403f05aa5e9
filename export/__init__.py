"""export subpackage of ugotme."""
