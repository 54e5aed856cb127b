"""Log the first occurrence of each kind of problem, count them all."""

from __future__ import annotations

from collections import Counter


class OnceLogger:
    """Wraps an rclpy logger: warning(code, text) logs text the first time code is seen;
    later ones are counted (see .counts) and logged at debug level, so a flood of bad
    messages cannot flood the log."""

    def __init__(self, logger) -> None:
        self.logger = logger
        self.counts: Counter[str] = Counter()

    def warning(self, code: str, text: str) -> None:
        self.counts[code] += 1
        if self.counts[code] == 1:
            self.logger.warning(f"{text} (logged once; later ones are counted)")
        else:
            self.logger.debug(text)
