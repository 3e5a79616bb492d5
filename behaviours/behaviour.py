"""The base class of every registered leaf behaviour (skills included).

It adds to py_trees' lifecycle only what every skill needs: its validated parameters,
blackboard ports resolved to scoped keys, and the run's backend, log and clock handed
over in ``setup``. Follow py_trees literally: start work in ``initialise``, poll in
``update``, cancel in ``terminate``.
"""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.common import Access, Status
from pydantic import BaseModel, TypeAdapter, ValidationError

from funnels.behaviours.registry import Ref


class SkillError(Exception):
    """An expected failure (missing keypoints, refused action): the node FAILS with it."""


class BehaviourCrashed(Exception):
    """An unexpected exception inside a behaviour, annotated with the node's name."""

    def __init__(self, node: str, error: BaseException) -> None:
        super().__init__(f"node '{node}' raised {type(error).__name__}: {error}")
        self.node = node
        self.error = error

    def __reduce__(self):  # rebuilt from its own arguments when it crosses to another process
        return type(self), (self.node, self.error)


class FunnelsBehaviour(py_trees.behaviour.Behaviour):
    """A py_trees behaviour with typed parameters and declared blackboard ports.

    Subclasses implement :meth:`on_initialise`, :meth:`on_update` and :meth:`on_terminate`
    (the py_trees lifecycle methods, guarded so a :class:`SkillError` becomes FAILURE
    with its message and any other exception names the node it came from).
    """

    node_type_name = "behaviour"

    def __init__(self, *, name: str, params: BaseModel, refs: dict[str, str] | None = None) -> None:
        super().__init__(name=name)
        self.params = params
        self.refs = refs or {}  # field -> absolute blackboard path
        self.source = ""  # "file:line:column" of the node, set by the loader
        self.backend: Any = None
        self.log: Any = None
        self.clock: Any = None
        self._bb = self.attach_blackboard_client(name=name)
        fields = type(params).model_fields
        for field_name, path in self.refs.items():
            extra = fields[field_name].json_schema_extra if field_name in fields else None
            port = extra.get("port") if isinstance(extra, dict) else "input"
            self._bb.register_key(key=path, access=Access.WRITE if port == "output" else Access.READ)

    # ------------------------------------------------------------------ lifecycle
    def setup(self, **kwargs: Any) -> None:
        self.backend = kwargs.get("backend")
        self.log = kwargs.get("log") or _DiscardLog()
        self.clock = kwargs.get("clock")
        self.on_setup()

    def initialise(self) -> None:
        self.feedback_message = ""
        try:
            self.on_initialise()
        except SkillError as exc:
            self._initialise_failed = str(exc)
        except Exception as exc:
            raise BehaviourCrashed(self.name, exc) from exc
        else:
            self._initialise_failed = ""

    def update(self) -> Status:
        if getattr(self, "_initialise_failed", ""):
            self.feedback_message = self._initialise_failed
            return Status.FAILURE
        try:
            return self.on_update()
        except SkillError as exc:
            self.feedback_message = str(exc)
            return Status.FAILURE
        except Exception as exc:
            raise BehaviourCrashed(self.name, exc) from exc

    def terminate(self, new_status: Status) -> None:
        try:
            self.on_terminate(new_status)
        except Exception as exc:
            raise BehaviourCrashed(self.name, exc) from exc

    def on_setup(self) -> None:
        """Once, before the first tick (backend, log and clock are set)."""

    def on_initialise(self) -> None:
        """Each time the behaviour starts: begin work here."""

    def on_update(self) -> Status:
        """Each tick while running: poll and report."""
        return Status.SUCCESS

    def on_terminate(self, new_status: Status) -> None:
        """When finished or pre-empted (``new_status`` INVALID): cancel work here."""

    # ------------------------------------------------------------------ ports
    def read(self, field: str) -> Any:
        """The parameter ``field``: its literal, or the blackboard value it references,
        checked against the declared type."""
        value = getattr(self.params, field)
        if not isinstance(value, Ref):
            return value
        path = self.refs[field]
        if not self._bb.exists(path):
            raise SkillError(f"blackboard key '{value.key}' ({path}) is not set; '{field}' needs it")
        raw = self._bb.get(path)
        annotation = type(self.params).model_fields[field].annotation
        try:
            return _adapter(annotation).validate_python(raw)
        except ValidationError as exc:
            found = type(raw).__name__
            raise SkillError(
                f"blackboard key '{value.key}' holds a {found}, but '{field}' expects "
                f"{exc.errors()[0]['msg'].lower()}"
            ) from None

    def write(self, field: str, value: Any) -> None:
        """Write ``value`` to the blackboard key the output ``field`` names."""
        self._bb.set(self.refs[field], value, overwrite=True)

    def now(self) -> float:
        """The run's clock (simulated seconds on the sim backend)."""
        return float(self.clock()) if self.clock is not None else 0.0


_ADAPTERS: dict[Any, TypeAdapter] = {}


def _adapter(annotation: Any) -> TypeAdapter:
    try:
        return _ADAPTERS[annotation]
    except (KeyError, TypeError):
        adapter = TypeAdapter(annotation)
        try:
            _ADAPTERS[annotation] = adapter
        except TypeError:
            pass
        return adapter


class _DiscardLog:
    """Stands in for the tick log when a behaviour is set up without one (unit tests)."""

    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None
