"""Errors for bad model input: one line naming the file, the field and the problem.

``ModelError`` is the one exception type a user of a model file catches; its message is
``<file>: <field>: <problem>`` (the parts that are known), on one line.  Subclasses:

* ``ExpressionError``: an expression could not be parsed (no file yet: the caller that knows
  the file attaches it with :meth:`ModelError.at`);
* ``ResourceLimit``: an input exceeds a documented size limit (``limit_name`` names the
  module constant, ``value`` and ``limit`` are the numbers compared).
"""
from __future__ import annotations

MAX_ECHO = 60          # characters of user text echoed in a message (then an ellipsis)


def echo(text, limit: int = MAX_ECHO) -> str:
    """``repr`` of user text, cut to about ``limit`` characters with an ellipsis.

    Parameters
    ----------
    text : object
        The user's text (converted with ``str``).
    limit : int, optional
        About how many characters to keep.

    Returns
    -------
    str
        The quoted, possibly shortened text.
    """
    s = text if isinstance(text, str) else str(text)
    s = " ".join(s.split())                 # one line
    if len(s) > limit:
        return repr(s[:limit]) + "..." + f" ({len(s)} characters)"
    return repr(s)


def clip(text, limit: int = 30) -> str:
    """User text used as a field name: one line, cut to ``limit`` characters (no quotes).

    Parameters
    ----------
    text : object
        The user's text (converted with ``str``).
    limit : int, optional
        How many characters to keep.

    Returns
    -------
    str
        The text on one line, shortened with ``...`` beyond ``limit``.
    """
    s = "".join(c if c.isprintable() else "?" for c in str(text))
    return s if len(s) <= limit else s[:limit] + "..."


def _one_line(problem) -> str:
    s = " ".join(str(problem).split())
    return s if len(s) <= 1000 else s[:1000] + "..."


def _clone(err):
    e = Exception.__new__(type(err))
    e.__dict__.update(err.__dict__)
    e.args = err.args
    return e


def _restore(cls, state, args):
    e = Exception.__new__(cls)
    e.__dict__.update(state)
    e.args = args
    return e


class ModelError(ValueError):
    """A model file or spec is bad: one line naming the source, the field and the problem.

    Parameters
    ----------
    source : str
        The file (or "<dict>") the model came from.
    field : str
        The table or key at fault, e.g. "matrices.A".
    problem : str
        What is wrong, in one line.
    """

    def __init__(self, source, field, problem):
        self.source, self.field, self.problem = source, field, _one_line(problem)
        super().__init__(self._message())

    def _message(self):
        parts = [str(p) for p in (self.source, self.field) if p] + [self.problem]
        return ": ".join("".join(c if c.isprintable() else "?" for c in p) for p in parts)

    def __reduce__(self):          # picklable although __init__ takes three arguments
        return _restore, (type(self), dict(self.__dict__), self.args)

    def at(self, source, field=None):
        """The same error located in ``source`` (and ``field`` when the error has none).

        Parameters
        ----------
        source : str
            The file (or ``<dict>``) the error is in.
        field : str, optional
            The field, used only when the error names none.

        Returns
        -------
        ModelError
            The same kind of error with the location filled in.
        """
        e = _clone(self)
        e.source = source if source else self.source
        if field and not self.field:
            e.field = field
        e.args = (e._message(),)
        return e


class ExpressionError(ModelError):
    """An expression in a model could not be parsed (the message says where and why).

    Parameters
    ----------
    where : str
        The field of the model file (e.g. ``matrices.A[1][0]``).
    problem : str
        What is wrong, in one line.
    """

    def __init__(self, where, problem):
        super().__init__(None, where, problem)


class ResourceLimit(ExpressionError):
    """An input exceeds a size limit; ``value`` and ``limit`` are the numbers compared.

    Parameters
    ----------
    where : str
        The field of the model file.
    problem : str
        What is wrong, in one line.
    value, limit : int, optional
        The size found and the limit it exceeds.
    limit_name : str, optional
        The name of the limit (a ``MAX_...`` constant, documented in docs/model-file.md).
    """

    def __init__(self, where, problem, value=None, limit=None, limit_name=None):
        self.value, self.limit, self.limit_name = value, limit, limit_name
        super().__init__(where, problem)
