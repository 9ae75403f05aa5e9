"""robot_client subpackage of ugotme."""
