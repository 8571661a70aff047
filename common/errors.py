"""The one error type for bad input that a user gave: a file, a flag, a parameter.

Everything that refuses a user's file or flag raises a subclass of :class:`InputError` (``ParamsError``,
``RecordingError``, ``ScenarioError``, ``McapError``, ``ZenohConfigError``, a bad ``--robot``, …) with one
line that names the file or flag and what is wrong; ``artrack`` (services/cli.py) prints that line and exits
with 2, no traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input from the user; the text is one line naming the file or flag and what is wrong."""
