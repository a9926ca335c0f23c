"""perception layer of connav."""
