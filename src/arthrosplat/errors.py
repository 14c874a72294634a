"""The one exception type that reaches users as a clear message instead of a traceback."""


class ArthrosplatError(Exception):
    """Bad input or an unusable artefact: the CLI prints ``arthrosplat: error: <message>``, exits 2.

    Raise it with a message that names the offending file, key or value and, where possible,
    what to do about it. Programming errors stay ordinary exceptions.
    """
