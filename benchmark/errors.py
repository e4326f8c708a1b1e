"""Errors that the CLI turns into one line on stderr and exit code 2."""

import importlib


def one_line(text) -> str:
    """`text` with its line breaks joined by '; ' (a message from a library may span lines)."""
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


class BenchError(Exception):
    """A user-facing error: bad input, unknown name, missing tool.

    The message is the whole story: it names the file, line or column and what was expected.
    It is always one line.
    """

    exit_code = 2

    def __init__(self, message=""):
        super().__init__(one_line(message))


def check_draws(value, minimum: int = 0) -> int:
    """`value` if it is a whole number of bootstrap draws >= `minimum`, else BenchError naming
    --bootstrap (0 draws: tables without intervals)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise BenchError(f"--bootstrap {value}: expected an integer >= {minimum}")
    return value


class BadInput(BenchError):
    """Input data that cannot be read as the format it claims to be.

    `line` and `column` are 1-based, as an editor shows them.
    """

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
        plural = kind[:-2] + "es" if kind.endswith("is") else kind + "s"     # analysis -> analyses
        super().__init__(f"unknown {kind} '{name}'; valid {plural}: {', '.join(sorted(valid))}")


class MissingDependency(BenchError):
    """An optional dependency that is not installed; the message names the extra that installs it."""

    def __init__(self, module: str, extra: str, purpose: str):
        super().__init__(f"{purpose} needs the Python module '{module}', which is not installed: "
                         f"pip install 'bat-bench[{extra}]'")
        self.module, self.extra = module, extra


def require(module: str, extra: str, purpose: str):
    """The imported `module`, or MissingDependency naming `extra` (also when one of the module's
    own dependencies is missing: the extra installs those too)."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError:
        raise MissingDependency(module, extra, purpose) from None
