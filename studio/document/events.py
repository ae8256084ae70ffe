"""A small evented base for the document layer (no Qt).

An :class:`EventEmitter` has named events. Listeners are called with one :class:`Event`
argument whose attributes are the keyword arguments given to :meth:`EventEmitter.emit`::

    doc.connect("landmarks_changed", self._on_landmarks_changed)

    def _on_landmarks_changed(self, event):
        redraw(event.clip_id, event.frame_index)

Emitters emit only on a real change: the document compares the new value with the old one
(:func:`values_equal`, which treats arrays with ``numpy.array_equal``) before emitting.

Inside ``with emitter.batch():`` emissions are queued and delivered once when the outermost
batch ends, with repeated emissions of the same event and the same info coalesced into one
(glue's ``delay_callback``). ``with emitter.blocked():`` drops emissions instead.

Bound methods are held by weak reference (napari does the same), so a closed panel that
forgot to disconnect is not kept alive and stops receiving events; plain functions and
lambdas are held strongly.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Callable, Hashable, Iterable, Iterator
from typing import Any

import numpy as np

Callback = Callable[["Event"], Any]

ANY = "*"
"""Connect to this name to receive every event of an emitter."""


class Event:
    """One emission: ``name``, ``source`` (the emitter) and the info as attributes.

    ``event.info`` is the info dict; ``event.clip_id`` is ``event.info["clip_id"]``.
    """

    __slots__ = ("name", "source", "info")

    def __init__(self, name: str, source: Any, info: dict[str, Any]):
        self.name = name
        self.source = source
        self.info = info

    def __getattr__(self, key: str) -> Any:
        try:
            return self.info[key]
        except KeyError:
            raise AttributeError(f"event {self.name!r} has no info {key!r}") from None

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.info.items())
        return f"Event({self.name}: {args})"


def values_equal(a: Any, b: Any) -> bool:
    """Equality that works for arrays (same shape and values, NaN equal to NaN) and for
    containers or dataclasses defining ``__eq__``. ``None`` equals only ``None``."""
    if a is b:
        return True
    if a is None or b is None:
        return False
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            return False
        try:
            return bool(np.array_equal(a, b, equal_nan=True))
        except TypeError:  # dtypes without NaN (strings, objects)
            return bool(np.array_equal(a, b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return (
            type(a) is type(b)
            and len(a) == len(b)
            and all(values_equal(x, y) for x, y in zip(a, b))
        )
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(values_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True  # NaN == NaN for the purpose of "did it change"
    return bool(a == b)


def _freeze(value: Any) -> Hashable:
    """A hashable stand-in for an info value, used to coalesce identical emissions."""
    if isinstance(value, np.ndarray):
        return ("ndarray", value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, (set, frozenset)):
        return frozenset(_freeze(v) for v in value)
    if isinstance(value, dict):
        return tuple(sorted((k, _freeze(v)) for k, v in value.items()))
    try:
        hash(value)
    except TypeError:
        return ("id", id(value))
    return value


class _Ref:
    """A listener reference: weak for bound methods, strong otherwise."""

    __slots__ = ("_strong", "_weak")

    def __init__(self, callback: Callback):
        if hasattr(callback, "__self__") and hasattr(callback, "__func__"):
            self._weak: weakref.WeakMethod | None = weakref.WeakMethod(callback)
            self._strong = None
        else:
            self._weak = None
            self._strong = callback

    def get(self) -> Callback | None:
        return self._strong if self._weak is None else self._weak()

    def matches(self, callback: Callback) -> bool:
        return self.get() == callback


class EventEmitter:
    """Named events with connect/disconnect/emit and batched, coalesced delivery.

    Subclasses list their event names in ``EVENTS``; connecting to or emitting an unknown
    name raises ``ValueError`` (a typo would otherwise be a silent bug). An empty
    ``EVENTS`` accepts any name.
    """

    EVENTS: tuple[str, ...] = ()

    def __init__(self) -> None:
        self._listeners: dict[str, list[_Ref]] = {}
        self._batch_depth = 0
        self._pending: dict[tuple[str, Hashable], Event] = {}
        self._blocked: list[frozenset[str] | None] = []

    # ------------------------------------------------------------------ subscription
    def _check_name(self, name: str) -> None:
        if self.EVENTS and name != ANY and name not in self.EVENTS:
            raise ValueError(
                f"{type(self).__name__} has no event {name!r}; events: {', '.join(self.EVENTS)}"
            )

    def connect(self, name: str, callback: Callback) -> Callback:
        """Call ``callback(event)`` whenever ``name`` is emitted (``"*"``: every event).

        Returns ``callback``, so this works as a decorator. Connecting the same callback
        twice to the same event has no further effect.
        """
        self._check_name(name)
        if not callable(callback):
            raise TypeError(f"callback for {name!r} is not callable: {callback!r}")
        refs = self._listeners.setdefault(name, [])
        if not any(r.matches(callback) for r in refs):
            refs.append(_Ref(callback))
        return callback

    def disconnect(self, name: str | None = None, callback: Callback | None = None) -> None:
        """Remove ``callback`` from ``name``; from every event when ``name`` is None; every
        listener of ``name`` when ``callback`` is None; everything when both are None.
        Disconnecting something not connected is not an error."""
        names = list(self._listeners) if name is None else [name]
        if name is not None:
            self._check_name(name)
        for n in names:
            if callback is None:
                self._listeners.pop(n, None)
            else:
                refs = self._listeners.get(n, [])
                refs[:] = [r for r in refs if not r.matches(callback)]

    def listeners(self, name: str) -> list[Callback]:
        """The live callbacks connected to ``name`` (not including ``"*"`` listeners)."""
        return [cb for r in self._listeners.get(name, []) if (cb := r.get()) is not None]

    # ------------------------------------------------------------------ emission
    def emit(self, name: str, /, **info: Any) -> None:
        """Emit ``name`` with ``info``; queued and coalesced while a batch is open."""
        self._check_name(name)
        if any(b is None or name in b for b in self._blocked):
            return
        event = Event(name, self, info)
        if self._batch_depth:
            key = (name, _freeze(info))
            self._pending.pop(key, None)  # re-insert: delivery order follows the last emit
            self._pending[key] = event
            return
        self._deliver(event)

    def _deliver(self, event: Event) -> None:
        for name in (event.name, ANY):
            refs = self._listeners.get(name)
            if not refs:
                continue
            dead = False
            for ref in list(refs):
                cb = ref.get()
                if cb is None:
                    dead = True
                    continue
                cb(event)
            if dead:
                refs[:] = [r for r in refs if r.get() is not None]

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Queue emissions until the outermost batch ends, then deliver each distinct
        (event, info) once. Nested batches join the outer one."""
        self._batch_depth += 1
        try:
            yield
        finally:
            self._batch_depth -= 1
            if self._batch_depth == 0:
                self._flush()

    def _flush(self) -> None:
        # Listeners may emit again while we deliver; those go straight out (depth is 0).
        pending, self._pending = self._pending, {}
        errors: list[BaseException] = []
        for event in pending.values():
            try:
                self._deliver(event)
            except Exception as e:  # deliver the rest, then re-raise the first failure
                errors.append(e)
        if errors:
            raise errors[0]

    @contextlib.contextmanager
    def blocked(self, names: Iterable[str] | None = None) -> Iterator[None]:
        """Drop (not queue) emissions of ``names`` (all events when None) inside the block."""
        block = None if names is None else frozenset(names)
        for n in block or ():
            self._check_name(n)
        self._blocked.append(block)
        try:
            yield
        finally:
            self._blocked.remove(block)

    @property
    def batching(self) -> bool:
        return self._batch_depth > 0
