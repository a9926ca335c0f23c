"""world layer of connav."""
