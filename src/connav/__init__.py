"""connav: continual object navigation via data-free knowledge transfer between robots (CON)."""

from __future__ import annotations

__version__ = "0.1.0"
