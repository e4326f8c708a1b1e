"""Errors that the CLI turns into one line on stderr and exit code 2."""


class BenchError(Exception):
    """A user-facing error: bad input, unknown name, missing tool.

    The message is the whole story: it names the file, line or column and what was expected.
    """

    exit_code = 2


class BadInput(BenchError):
    """Input data that cannot be read as the format it claims to be."""

    def __init__(self, path, what, line=None, column=None):
        where = str(path)
        if line is not None:
            where += f", line {line}"
        if column is not None:
            where += f", column {column}"
        super().__init__(f"{where}: {what}")
        self.path, self.line, self.column = path, line, column


class UnknownName(BenchError):
    """A model, dataset or protocol name that is not registered."""

    def __init__(self, kind, name, valid):
        super().__init__(f"unknown {kind} '{name}'; valid {kind}s: {', '.join(sorted(valid))}")
