"""Dataset sources: the built-in synthetic scene and readers for common RGB-D layouts."""
