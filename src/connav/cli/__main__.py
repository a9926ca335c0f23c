"""``python -m connav.cli``: the ``connav`` command."""

from __future__ import annotations

from connav.cli import main

main()
