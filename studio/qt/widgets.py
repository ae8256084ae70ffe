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
        parts = [f"<span style='color:#888'>{time.strftime('%H:%M')}</span>", html.escape(text)]
        if self.path is not None:
            f = QUrl.fromLocalFile(str(self.path)).toString()
            d = QUrl.fromLocalFile(str(self.path.parent)).toString()
            parts.append(
                f"<a href='{html.escape(f)}'>{html.escape(self.path.name)}</a> "
                f"(<a href='{html.escape(d)}'>folder</a>)"
            )
        colour = "" if ok else " style='color:#c0392b'"
        self.setText(f"<span{colour}>{' '.join(parts)}</span>")
        self.setToolTip("" if self.path is None else str(self.path))
        self.setVisible(True)

    def links(self) -> list[str]:
        """The local files the links open (output, folder)."""
        if self.path is None:
            return []
        return [str(self.path), str(self.path.parent)]


__all__ = ["ResultLine", "WheelGuard", "in_scroll_area", "install_wheel_guard"]
