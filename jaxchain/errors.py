"""Exceptions that tell the user what went wrong and where."""

from __future__ import annotations

import os


class DatasetError(ValueError):
    """A dataset file is malformed.

    The message names the file, the field or row, and what was expected.
    """

    def __init__(self, file: str | os.PathLike[str], where: str | None, message: str):
        self.file = str(file)
        self.where = where
        place = f"{self.file}" + (f", {where}" if where else "")
        super().__init__(f"{place}: {message}")


class InputError(ValueError):
    """A run condition, option or parameter value outside its accepted range.

    The message names the option (``--speed``, ``speed_m_s``, ``[run] teeth``) and
    what is accepted, on one line.
    """

    def __init__(self, name: str, detail: str):
        self.name = name
        self.detail = detail
        super().__init__(f"{name}: {detail}")

    def renamed(self, names: dict[str, str]) -> InputError:
        """The same error under the name ``names`` gives the option (``speed_m_s`` → ``--speed``)."""
        return InputError(names.get(self.name, self.name), self.detail)


class UnstableTimeStepError(ValueError):
    """A time step beyond the explicit stepper's stability limit was asked for."""


class SimulationDiverged(RuntimeError):
    """A simulation produced NaN or inf; the message says when and where."""

    def __init__(self, time_s: float, link: int, variant: int | None = None):
        self.time_s = float(time_s)
        self.link = int(link)
        self.variant = variant
        which = "" if variant is None else f" in variant {variant}"
        super().__init__(
            f"simulation diverged{which}: first non-finite value at t = {self.time_s:.4f} s "
            f"at link {self.link}"
        )
