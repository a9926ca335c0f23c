"""mapping layer of connav."""
