"""Decorators py_trees lacks: a timeout on the run's clock and repeat-until-a-condition.

Everything else (retry, repeat, inverter, one_shot, ...) is py_trees' own.
"""

from __future__ import annotations

from typing import Any, Callable

import py_trees
from py_trees.common import Status

from funnels.behaviours.conditions import Expression, ExpressionError, MissingKey


class ClockTimeout(py_trees.decorators.Timeout):
    """py_trees' Timeout, reading the run's clock (simulated time on the sim backend).

    py_trees' own reads ``time.monotonic()``, so a slow simulation would time out in wall
    seconds that are not robot seconds.
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, duration: float) -> None:
        super().__init__(name=name, child=child, duration=duration)
        self.clock: Callable[[], float] = lambda: 0.0

    def setup(self, **kwargs: Any) -> None:
        if kwargs.get("clock") is not None:
            self.clock = kwargs["clock"]

    def initialise(self) -> None:
        self.finish_time = self.clock() + self.duration
        self.feedback_message = ""

    def update(self) -> Status:
        now = self.clock()
        if self.decorated.status == Status.RUNNING and now >= self.finish_time:
            self.feedback_message = f"timed out after {self.duration:g} s"
            self.decorated.stop(Status.INVALID)
            return Status.FAILURE
        if self.decorated.status == Status.RUNNING:
            self.feedback_message = f"{self.finish_time - now:.1f} s left"
        return self.decorated.status


class ConditionError(Exception):
    """A condition could not be evaluated at run time; ``source`` is file:line:column."""

    def __init__(self, source: str, message: str) -> None:
        super().__init__(f"{source}: {message}")
        self.source = source
        self.message = message

    def __reduce__(self):  # rebuilt from its own arguments when it crosses to another process
        return type(self), (self.source, self.message)


class Until(py_trees.decorators.Decorator):
    """Re-run the child until ``condition`` holds after it succeeds (canonicalize until
    converged). FAILURE when the child fails or after ``max_attempts`` runs without it.

    The condition is also checked before the first attempt, so an already-converged
    state costs no action.
    """

    def __init__(
        self,
        name: str,
        child: py_trees.behaviour.Behaviour,
        condition: Expression,
        lookup: Callable[[str], Any],
        max_attempts: int | None = None,
        source: str = "",
    ) -> None:
        super().__init__(name=name, child=child)
        self.condition = condition
        self.lookup = lookup
        self.max_attempts = max_attempts
        self.source = source
        self.attempts = 0

    def initialise(self) -> None:
        self.attempts = 0
        self.feedback_message = ""

    def holds(self) -> bool:
        try:
            return bool(self.condition.evaluate(self.lookup))
        except MissingKey:
            return False  # not measured yet: not converged
        except ExpressionError as exc:
            raise ConditionError(self.source, f"condition '{self.condition.source}': {exc.message}") from None

    def tick(self):  # type: ignore[override]
        # Check before ticking the child, so a satisfied condition never starts it.
        if self.status != Status.RUNNING:
            self.initialise()
            if self.holds():
                self.feedback_message = "condition already holds"
                self.stop(Status.SUCCESS)
                self.status = Status.SUCCESS
                yield self
                return
        yield from super().tick()

    def update(self) -> Status:
        child = self.decorated.status
        if child == Status.RUNNING:
            return Status.RUNNING
        if child == Status.FAILURE:
            self.feedback_message = f"child failed after {self.attempts} attempts"
            return Status.FAILURE
        self.attempts += 1
        if self.holds():
            self.feedback_message = f"converged after {self.attempts} attempts"
            return Status.SUCCESS
        if self.max_attempts is not None and self.attempts >= self.max_attempts:
            self.feedback_message = f"not converged after {self.attempts} attempts"
            return Status.FAILURE
        self.feedback_message = f"attempt {self.attempts}: not converged yet"
        self.decorated.stop(Status.INVALID)  # re-initialise the child next tick
        return Status.RUNNING
