"""data layer of connav."""
