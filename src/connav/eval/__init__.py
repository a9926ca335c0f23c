"""eval layer of connav."""
