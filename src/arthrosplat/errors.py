"""The one exception type that reaches users as a clear message instead of a traceback.

What to raise:

- :class:`ArthrosplatError` for bad *user* input or an unusable artefact: a file, a flag, a
  manifest value, a run folder, a click in the viewer. The user can fix it, so the message names
  the offending file, key or value and what to do.
- ``ValueError`` / ``TypeError`` for misuse of the library by code: a wrong array shape or dtype,
  an argument of the wrong type, a value no user input can produce (a choice the command's parser
  already restricts). It stays a traceback: a bug to fix, not a message (kornia's convention).
- :class:`arthrosplat.options.ConfigError` (both an ``ArthrosplatError`` and a ``ValueError``) for a
  configuration value that cannot work, raised when a stage's configuration is built
  (``__post_init__``): from the user's flags at the command line, from code in the library.
"""


class ArthrosplatError(Exception):
    """Bad input or an unusable artefact: the CLI prints ``arthrosplat: error: <message>``, exits 2.

    Raise it with a message that names the offending file, key or value and, where possible,
    what to do about it. Programming errors raise ``ValueError`` / ``TypeError`` instead (see the
    module docstring).
    """
