"""motiond built-in plugins."""
