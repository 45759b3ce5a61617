"""The engine switch both sides of the bus share: ``native`` (the compiled kernels beside the Python
they mirror) or ``python`` (the readable reference they are tested against). Each side keeps its own
extension and its own message; the rule is one: a native engine that is not built falls back to
python, said once per process on stderr."""

from __future__ import annotations

import sys
from typing import Callable

ENGINES = ("native", "python")


class EngineChoice:
    """The fallback rule for one side's extension; ``fallback_line`` is what that side says."""

    def __init__(self, fallback_line: str) -> None:
        self.fallback_line = fallback_line
        self.said = False

    def resolve(self, requested: str, built: Callable[[], bool]) -> str:
        """The engine that will run: ``requested``, or python where ``built()`` is false."""
        if requested not in ENGINES:
            raise ValueError(f"engine {requested!r}: expected one of {', '.join(ENGINES)}")
        if requested == "native" and not built():
            if not self.said:
                print(self.fallback_line, file=sys.stderr)
                self.said = True
            return "python"
        return requested
