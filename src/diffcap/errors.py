"""One error type for bad input files, always naming the file and the problem."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """A user-supplied file or stream is malformed; the message names where and what."""

    def __init__(self, where: str | Path, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):
        # Pickled as its two arguments (the default would call __init__ with the joined message
        # alone and fail), so it crosses a process pool: `diffcap bench` measures in children.
        return (type(self), (self.where, self.problem))


def check_share(name: str, value: float) -> float:
    """``value`` as a float when it is a share in [0, 1] (NaN is not); ValueError naming
    ``name`` otherwise (a config's ``__post_init__`` check)."""
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value}")
    return float(value)
