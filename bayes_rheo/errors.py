"""The package's input errors: what the CLI reports in one line instead of a traceback.

Every one names the file (or option), the field and what was expected. Anything else
raised inside bayes_rheo is a bug and keeps its traceback.
"""


class InputError(Exception):
    """Input bayes_rheo cannot use: a dataset, a model spec, a result file or an option."""


class ResultError(InputError, ValueError):
    """A result file that is missing, unreadable or not written by ``bayes-rheo fit``."""


class OptionError(InputError, ValueError):
    """A command-line or function option outside what it accepts."""
