"""Small widget helpers every panel shares.

:class:`WheelGuard` -- value widgets (sliders, spin boxes, combo boxes) inside a scrollable
panel ignore the mouse wheel unless they have the keyboard focus, so a wheel turned to
scroll the panel scrolls it instead of silently changing whatever value passes under the
pointer (issue 9: 15 notches over the Parameters panel set a mode offset to -2.25 sd).
Click a control (or Tab to it) and the wheel changes it as before.

:class:`ResultLine` -- the short result a long job leaves in the panel that ran it ("Built
model A from 20 frames in 3.1 s: A.model.npz"), with a link to the output, until the next
run replaces it: the status bar's message is gone before one has read it.
"""

from __future__ import annotations

import html
import time
from pathlib import Path

from PySide6.QtCore import QEvent, QObject, Qt, QUrl
from PySide6.QtGui import QDesktopServices
from PySide6.QtWidgets import (
    QAbstractScrollArea,
    QAbstractSlider,
    QAbstractSpinBox,
    QApplication,
    QComboBox,
    QLabel,
    QProxyStyle,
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
    """The wheel guard (see the module docstring): an event filter on each value widget.

    When a value widget (not a scroll bar) is polished, which Qt does to every widget
    before it is first shown, the application style's :class:`_GuardStyle` hands it to
    :meth:`guard`: a widget with the ``WheelFocus`` policy gets ``StrongFocus`` (Qt would
    otherwise give it the focus on the wheel, before any filter runs), and the filter is
    installed on it, so a wheel event reaching it while it has no focus and sits in a
    scroll area is passed on to its parents (the scroll area scrolls). Widgets made later
    (a model's per-mode sliders) are polished when they are shown, so they are guarded as
    they appear. Only the value widgets' own events go through Python: the application-wide
    filter this was (up to 7a78d66) ran Python for every event of every object, ~13,000
    per main window of the tests, 0.3 of its 1.9 CPU s (bench/qt_window_cost.py: 1.59 s
    per window guarded per widget, 1.53 without a guard, under load 8-10).
    """

    def guard(self, w: QWidget) -> bool:
        """Guard ``w`` if it is a value widget (idempotent); returns whether it is one."""
        if not isinstance(w, _VALUE_WIDGETS) or _is_scroll_bar(w):
            return False
        if w.focusPolicy() == Qt.FocusPolicy.WheelFocus:
            w.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        w.installEventFilter(self)  # (installed again: moved to the front, never twice)
        return True

    def eventFilter(self, obj: QObject, ev: QEvent) -> bool:  # noqa: N802 - Qt override
        if ev.type() == QEvent.Type.Wheel and not obj.hasFocus() and in_scroll_area(obj):
            ev.ignore()  # not accepted: QApplication hands it to the parent
            return True
        return False


def _is_scroll_bar(obj: QObject) -> bool:
    return isinstance(obj, QScrollBar)


class _GuardStyle(QProxyStyle):
    """The application's own style (the same one, by name), which also hands every widget
    it polishes to the wheel guard: the one place Qt passes each new widget through
    before it is shown, without a filter on every event."""

    def __init__(self, key: str, guard: WheelGuard):
        if key:
            super().__init__(key)
        else:  # a style without a name: Qt's default one
            super().__init__()
        self._guard = guard

    def polish(self, arg):  # noqa: ANN001 - QWidget, QApplication or QPalette (overloads)
        super().polish(arg)
        if isinstance(arg, QWidget):
            self._guard.guard(arg)


_guard: WheelGuard | None = None
_style: _GuardStyle | None = None


def install_wheel_guard() -> WheelGuard:
    """Install the one :class:`WheelGuard` (idempotent): the application's style becomes
    a :class:`_GuardStyle` of the same style (which re-polishes the widgets that exist, so
    they are guarded too), and every value widget polished from then on is guarded. An
    application whose style is set again afterwards loses the guard for the widgets
    polished after that (the studio never sets one)."""
    global _guard, _style
    app = QApplication.instance()
    if app is None:
        raise RuntimeError("create the QApplication first")
    if _guard is None:
        _guard = WheelGuard(app)
    if app.style() is not _style or _style is None:
        _style = _GuardStyle(app.style().name(), _guard)
        app.setStyle(_style)
    return _guard


class ResultLine(QLabel):
    """The last result of a panel's job: ``HH:MM text`` and links to the output file and
    its folder (clicking one opens it with the desktop's program; ``open_url`` is
    replaceable in tests). Hidden until the first result."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        self.setWordWrap(True)
        self.setTextFormat(Qt.TextFormat.RichText)
        self.setTextInteractionFlags(
            Qt.TextInteractionFlag.LinksAccessibleByMouse
            | Qt.TextInteractionFlag.TextSelectableByMouse
        )
        self.setFocusPolicy(Qt.FocusPolicy.NoFocus)  # (a link must not take the keys)
        self.linkActivated.connect(lambda url: self.open_url(QUrl(url)))
        self.open_url = QDesktopServices.openUrl
        self.path: Path | None = None
        self.plain = ""
        self.setVisible(False)

    def show_result(self, text: str, path: str | Path | None = None, ok: bool = True) -> None:
        """Show ``text`` (plain), then links to ``path`` and its folder when given."""
        self.path = None if path is None else Path(path)
        self.plain = text
        # (lazily: studio.qt.panels imports the panels, which import this module)
        from studio.qt.panels.style import hint_colour, readable

        stamp = f"<span style='color:{hint_colour()}'>{time.strftime('%H:%M')}</span>"
        parts = [stamp, html.escape(text)]
        if self.path is not None:
            f = QUrl.fromLocalFile(str(self.path)).toString()
            d = QUrl.fromLocalFile(str(self.path.parent)).toString()
            parts.append(
                f"<a href='{html.escape(f)}'>{html.escape(self.path.name)}</a> "
                f"(<a href='{html.escape(d)}'>folder</a>)"
            )
        colour = "" if ok else f" style='color:{readable((192, 57, 43))}'"
        self.setText(f"<span{colour}>{' '.join(parts)}</span>")
        self.setToolTip("" if self.path is None else str(self.path))
        self.setVisible(True)

    def links(self) -> list[str]:
        """The local files the links open (output, folder)."""
        if self.path is None:
            return []
        return [str(self.path), str(self.path.parent)]


__all__ = ["ResultLine", "WheelGuard", "in_scroll_area", "install_wheel_guard"]
