"""transfer layer of connav."""
