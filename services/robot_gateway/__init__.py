"""robot_gateway package."""
