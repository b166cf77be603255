"""The pipeline's exception hierarchy.

Every error a user can cause is an `InputError` (exit code 2) whose message is one line:
what is wrong, where (file and field), and how to fix it. A stage that fails while running
raises `StageFailed` (exit code 1). Library code raises these; only the CLI turns them into
exit codes.
"""

from __future__ import annotations


class PipelineError(Exception):
    """Base of every error the pipeline raises on purpose."""

    exit_code = 1


class InputError(PipelineError):
    """Bad input or usage: the user can fix it. Exit code 2."""

    exit_code = 2


class ManifestError(InputError):
    """The capture manifest (or a file it names) is invalid."""

    def __init__(self, source: str, field: str, problem: str, fix: str = ""):
        self.source = source
        self.field = field
        self.problem = problem
        self.fix = fix
        where = f"{source}: {field}" if field else source
        message = f"{where}: {problem}"
        if fix:
            message += f"; {fix}"
        super().__init__(message)


class ConfigError(InputError):
    """A preset, config file or --set override is invalid."""


class UsageError(InputError):
    """The command line asks for something impossible (unknown stage, bad combination)."""


class WorkDirBusy(InputError):
    """Another run holds the work directory's lock."""


class StageFailed(PipelineError):
    """A stage raised or crashed while running. Exit code 1."""

    def __init__(self, stage: str, message: str, log_path: str | None = None, traceback: str = ""):
        self.stage = stage
        self.log_path = log_path
        self.traceback = traceback
        text = f"stage {stage} failed: {message}"
        if log_path:
            text += f" (log: {log_path})"
        super().__init__(text)


class StageInputError(InputError):
    """Raised by a stage when the capture's content (not its code) is at fault, e.g. a corrupt image.

    The runner reports it like any bad input: one line, exit code 2.
    """
