"""Small widget helpers every panel shares.

:class:`WheelGuard` -- value widgets (sliders, spin boxes, combo boxes) inside a scrollable
panel ignore the mouse wheel unless they have the keyboard focus, so a wheel turned to
scroll the panel scrolls it instead of silently changing whatever value passes under the
pointer (issue 9: 15 notches over the Parameters panel set a mode offset to -2.25 sd).
Click a control (or Tab to it) and the wheel changes it as before.
"""

from __future__ import annotations

from PySide6.QtCore import QEvent, QObject, Qt
from PySide6.QtWidgets import (
    QAbstractScrollArea,
    QAbstractSlider,
    QAbstractSpinBox,
    QApplication,
    QComboBox,
    QScrollBar,
    QWidget,
)

_VALUE_WIDGETS = (QAbstractSlider, QAbstractSpinBox, QComboBox)


def in_scroll_area(w: QWidget) -> bool:
    """Whether ``w`` sits inside a scroll area (a scrollable panel, a list's viewport ...)."""
    p = w.parentWidget()
    while p is not None:
        if isinstance(p, QAbstractScrollArea):
            return True
        p = p.parentWidget()
    return False


class WheelGuard(QObject):
    """An application-wide event filter (see the module docstring).

    A value widget in a scroll area gets the ``StrongFocus`` policy when it is first
    polished (Qt would otherwise give it the focus on the wheel, before any filter runs),
    and a wheel event reaching it while it has no focus is passed on to its parents (the
    scroll area scrolls). A scroll bar is a slider too but is left alone.
    """

    def eventFilter(self, obj: QObject, ev: QEvent) -> bool:  # noqa: N802 - Qt override
        t = ev.type()
        if t == QEvent.Type.Wheel:
            if (
                isinstance(obj, _VALUE_WIDGETS)
                and not _is_scroll_bar(obj)
                and not obj.hasFocus()
                and in_scroll_area(obj)
            ):
                ev.ignore()  # not accepted: QApplication hands it to the parent
                return True
        elif t == QEvent.Type.Polish:
            if isinstance(obj, _VALUE_WIDGETS) and not _is_scroll_bar(obj):
                if obj.focusPolicy() == Qt.FocusPolicy.WheelFocus:
                    obj.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        return False


def _is_scroll_bar(obj: QObject) -> bool:
    return isinstance(obj, QScrollBar)


_guard: WheelGuard | None = None


def install_wheel_guard() -> WheelGuard:
    """Install the one :class:`WheelGuard` on the application (idempotent)."""
    global _guard
    app = QApplication.instance()
    if app is None:
        raise RuntimeError("create the QApplication first")
    if _guard is None:
        _guard = WheelGuard(app)
        app.installEventFilter(_guard)
    return _guard


__all__ = ["WheelGuard", "in_scroll_area", "install_wheel_guard"]
