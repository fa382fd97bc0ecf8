"""The errors a user can cause (a bad setting, file or folder), as opposed to bugs.

The command line prints these as one line and exits with status 2 (``--debug`` shows the
traceback); anything else is a bug and keeps its traceback. Each also derives from the built-in
type older code and tests catch (ValueError, FileNotFoundError, OSError)."""
from __future__ import annotations


class UserError(Exception):
    """A mistake in the input, the settings or the environment, explained by its message."""


class ConfigError(UserError, ValueError):
    """A configuration field with a wrong type or value; the message names the field."""


class RunFolderError(UserError, FileExistsError):
    """A run folder that cannot be used as asked (not empty without --resume/--overwrite)."""


class CheckpointError(UserError, ValueError):
    """A checkpoint that is missing, unreadable or from another configuration."""


class MissingCheckpoint(CheckpointError, FileNotFoundError):
    """No checkpoint where --resume looks for one."""


class OutputError(UserError, OSError):
    """An output file that could not be written (disk full, no permission); the previous
    version of the file, if any, is left as it was."""


class Interrupted(UserError):
    """Training stopped by SIGINT/SIGTERM after writing a checkpoint (resume with --resume)."""


class NotARunFolder(UserError, FileNotFoundError):
    """A folder given as a trained run that has no config.json."""
