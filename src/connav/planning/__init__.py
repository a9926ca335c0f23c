"""planning layer of connav."""
