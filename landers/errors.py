"""The one error type for input a user can fix.

Every layer raises :class:`InputError` for bad input (an unknown lander, a setting out
of range, a damaged or foreign file, a folder made with other settings). Its message is
one line that names the field and the fix. The ``pinpoint`` command line prints that
line and exits with status 2. Any other exception is a bug in the code: the command line
lets it show its traceback and exit with status 1.
"""


class InputError(ValueError):
    """Bad input or state that the user can fix; the message names the field and the fix."""


def raise_first_bad(section: str, settings, checks) -> None:
    """Raises InputError for the first (field, ok, why) in ``checks`` whose ok is false,
    naming ``section.field``, its value and the rule."""
    for field, ok, why in checks:
        if not ok:
            raise InputError(f"setting {section}.{field} {why}, got {getattr(settings, field.split('/')[0], None)!r}")
