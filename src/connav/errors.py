"""The one exception type that the command line turns into a single clear error line."""

from __future__ import annotations


class ConnavError(Exception):
    """Bad input from a user, a file or the network: the message names what is wrong."""
