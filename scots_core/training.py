"""What every training loop shares: (step, info) rows every `every` steps and at the last step."""

from __future__ import annotations

from collections.abc import Callable

LogFn = Callable[[int, dict[str, float]], None]


class TrainLog:
    def __init__(self, every: int, total: int, on_log: LogFn | None = None):
        self.every, self.total, self.on_log = every, total, on_log
        self.rows: list[tuple[int, dict[str, float]]] = []

    def due(self, step: int) -> bool:
        return step % self.every == 0 or step == self.total

    def add(self, step: int, info: dict[str, float]) -> None:
        self.rows.append((step, info))
        if self.on_log is not None:
            self.on_log(step, info)
