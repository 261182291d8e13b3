"""The stage graph: registration, dependency closure and topological order."""

from __future__ import annotations

from collections.abc import Iterable

from morfeo_calib.errors import MorfeoError
from morfeo_calib.pipeline.stage import Stage


class UnknownStageError(MorfeoError):
    """A stage named on the command line (or as an input) does not exist."""


class StageGraph:
    """A set of stages keyed by name; inputs must name stages of the same graph."""

    def __init__(self, stages: Iterable[Stage] = ()):
        self._stages: dict[str, Stage] = {}
        for s in stages:
            self.add(s)

    def add(self, stage: Stage) -> Stage:
        if stage.name in self._stages:
            raise ValueError(f"stage {stage.name!r} registered twice")
        self._stages[stage.name] = stage
        return stage

    def __contains__(self, name: str) -> bool:
        return name in self._stages

    def __getitem__(self, name: str) -> Stage:
        try:
            return self._stages[name]
        except KeyError:
            raise UnknownStageError(
                f"unknown stage {name!r}; known stages: {', '.join(self.names()) or 'none'}"
            ) from None

    def names(self) -> list[str]:
        return list(self._stages)

    def order(self, targets: Iterable[str] | None = None) -> list[Stage]:
        """The targets and everything they need, inputs before the stages that read them."""
        wanted = list(targets) if targets else self.names()
        out: list[Stage] = []
        state: dict[str, int] = {}  # 1 = visiting, 2 = done

        def visit(name: str, chain: tuple[str, ...]) -> None:
            if state.get(name) == 2:
                return
            if state.get(name) == 1:
                raise ValueError(f"stage cycle: {' -> '.join(chain + (name,))}")
            state[name] = 1
            stage = self[name]
            for dep in stage.inputs:
                visit(dep, chain + (name,))
            state[name] = 2
            out.append(stage)

        for name in wanted:
            visit(name, ())
        return out
