"""User-facing input errors: one clear message naming file, field and expectation.

Every problem with what the user handed us (survey file, frames, poses, camera,
catalogue, gbXML) is raised as :class:`InputError`; the CLI prints its message
and exits with status 2. Nothing is written to the cache before inputs validate.
"""
from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input.

    Parameters
    ----------
    file : path of the offending file (or None when it is a command-line value)
    field : the field / key / column at fault (dotted path), or None
    message : what is wrong and what was expected
    line : 1-based line number where there is one
    """

    exit_code = 2

    def __init__(self, file: str | Path | None, field: str | None, message: str,
                 line: int | None = None):
        self.file = str(file) if file is not None else None
        self.field = field
        self.line = line
        self.detail = message
        super().__init__(self.format())

    def format(self) -> str:
        where = self.file or "<command line>"
        if self.line is not None:
            where += f":{self.line}"
        if self.field:
            where += f": field '{self.field}'"
        return f"{where}: {self.detail}"


class PipelineError(Exception):
    """A defect in pipeline.yaml (cycle, unknown input, missing function): a developer error."""

    exit_code = 2
