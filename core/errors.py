"""The one root of the errors a user can fix (bad settings, a world or mesh the bake
cannot use, a corrupt file): ``PRTError``.  Every entry point (operators, the CLI,
live relighting) catches it in one place and shows its message; nothing has been
changed when it is raised.  Anything else is a bug and keeps its traceback."""


class PRTError(Exception):
    """A problem the user can fix; the message says what and how, and nothing
    has been changed."""
