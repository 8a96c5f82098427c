"""Error messages for our command-line tools."""

from __future__ import annotations


def explain_parsing_error(error: BaseException) -> str:
    """``error: ...`` with the whole cause chain: draccus hides a config's own ValueError ("unknown task
    ...; valid choices ...") behind "Couldn't instantiate class", and the root cause is what names the
    problem and the fix."""
    causes = [str(error)]
    while error.__cause__ is not None:
        error = error.__cause__
        causes.append(f"{type(error).__name__}: {error}")
    return "error: " + "\n  caused by ".join(causes)
