"""User-facing errors: the CLI prints their message on one line and exits 2."""


class PinpointError(ValueError):
    """Bad input or state that the user can fix; the message names the field and the fix."""
