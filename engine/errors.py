"""The one error hierarchy of ChoreoGraph Live: every failure a user can cause is a ChoreoError."""


class ChoreoError(Exception):
    """Base of every error ChoreoGraph raises on purpose; its message is one line for the user."""


class InputError(ChoreoError):
    """A user-supplied file or signal is missing, unreadable or unusable (names the file and why)."""


class LibraryFormatError(ChoreoError):
    """A library file is corrupt, of an unknown version, or inconsistent with itself."""


class CheckpointError(ChoreoError):
    """A model checkpoint is corrupt, of another format version, or for another skeleton/config."""


class ConfigError(ChoreoError):
    """Settings that contradict each other or what the models were trained with."""
