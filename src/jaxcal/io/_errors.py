"""The error of a bad pose or result file, and how messages name the caller's options."""

from __future__ import annotations

import os
from collections.abc import Mapping

__all__ = ["PYTHON", "PoseFileError", "Spelling"]


class PoseFileError(ValueError):
    """A pose or result file that cannot be used.

    ``str(err)`` reads ``"<file> <where>: <reason>"``; the parts are also available as
    ``err.path``, ``err.where`` (e.g. ``"line 7"``, ``"row 3 (line 4)"``, ``"record 2"``,
    or ``None``) and ``err.reason``.

    **Arguments:**

    - ``path``: the file.
    - ``reason``: what is wrong, one line.
    - ``where``: the place in the file, or ``None`` for the whole file.
    """

    def __init__(self, path, reason: str, where: str | None = None):
        self.path = os.fspath(path)
        self.where = where
        self.reason = reason
        place = f"{self.path} {where}" if where else self.path
        super().__init__(f"{place}: {reason}")

    def __reduce__(self):
        return (self.__class__, (self.path, self.reason, self.where))


_NO_VALUE = object()


class Spelling:
    """How an error message names one of the caller's options.

    The library's messages name keyword arguments (``columns=``, ``quaternion_order='wxyz'``);
    the command line passes a :class:`Spelling` that names its flags instead
    (``--camera-columns``, ``--quaternion-order wxyz``), so that a message tells the user what
    to type.

    **Arguments:**

    - ``flags``: ``{keyword: flag}``, e.g. ``{"columns": "--camera-columns"}``; a keyword
      without a flag is spelled as a keyword argument.
    """

    def __init__(self, flags: Mapping[str, str] | None = None):
        self.flags = dict(flags or {})

    def __call__(self, name: str, value=_NO_VALUE, *, literal: bool = False) -> str:
        """The option ``name``, alone or with ``value``.

        **Arguments:**

        - ``name``: the keyword argument, e.g. ``"quaternion_order"``.
        - ``value``: a value to show with it: ``quaternion_order='wxyz'`` as a keyword
          (``repr``), ``--quaternion-order wxyz`` as a flag.
        - ``literal``: ``value`` is an example written as is (``columns=[...]``); a flag is
          then shown alone.

        **Returns:** the text for the message.
        """
        flag = self.flags.get(name)
        if flag is None:
            if value is _NO_VALUE:
                return f"{name}="
            return f"{name}={value}" if literal else f"{name}={value!r}"
        if value is _NO_VALUE or literal:
            return flag
        return f"{flag} {value}"


#: The library's spelling: keyword arguments.
PYTHON = Spelling()
