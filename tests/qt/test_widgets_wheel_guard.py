"""The wheel guard installed per value widget (studio/qt/widgets.py): what it promises
still holds, for widgets that exist when it is installed and for widgets made later.

The promise (issue 9): a slider, spin box or combo box inside a scroll area ignores the
wheel unless it has the keyboard focus (the wheel event is left unaccepted, so Qt hands a
real one to the parents and the scroll area scrolls), and the wheel never gives it the
focus; focused, the wheel changes it as before; a scroll bar, and a value widget outside
any scroll area, keep the wheel.
"""

from __future__ import annotations

import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (
    QApplication,
    QComboBox,
    QDoubleSpinBox,
    QLineEdit,
    QScrollArea,
    QSlider,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from studio.qt.widgets import install_wheel_guard
from tests.qt.events import send_wheel


def value(w) -> float:
    return w.currentIndex() if isinstance(w, QComboBox) else w.value()


def make_values(parent: QWidget | None = None) -> list[QWidget]:
    """A slider, two spin boxes and a combo box, each in the middle of its range."""
    s = QSlider(Qt.Orientation.Horizontal, parent)
    s.setRange(-10, 10)
    i = QSpinBox(parent)
    i.setRange(-10, 10)
    d = QDoubleSpinBox(parent)
    d.setRange(-1.0, 1.0)
    d.setSingleStep(0.1)
    c = QComboBox(parent)
    c.addItems(["a", "b", "c"])
    c.setCurrentIndex(1)
    return [s, i, d, c]


@pytest.fixture
def panel(qtbot):
    """A scrollable panel (taller than its view) holding value widgets and a line edit,
    made after the guard was installed, shown."""
    install_wheel_guard()
    return scroll_panel(qtbot)


def scroll_panel(qtbot):
    """(area, inner, layout, value widgets, line edit): value widgets and a line edit in a
    scroll area taller than its view, shown."""
    area = QScrollArea()
    inner = QWidget()
    lay = QVBoxLayout(inner)
    widgets = make_values()
    for w in widgets:
        lay.addWidget(w)
    edit = QLineEdit()
    lay.addWidget(edit)
    inner.setMinimumHeight(900)
    area.setWidget(inner)
    area.setWidgetResizable(True)
    area.resize(240, 200)
    qtbot.addWidget(area)
    area.show()
    qtbot.waitExposed(area)
    return area, inner, lay, widgets, edit


def check_guarded(w, focus_elsewhere: QWidget) -> None:
    focus_elsewhere.setFocus()
    QApplication.processEvents()
    assert not w.hasFocus()
    assert w.focusPolicy() == Qt.FocusPolicy.StrongFocus  # the wheel gives no focus
    before = value(w)
    for up in (True, False, False, True):
        assert not send_wheel(w, up)  # left to the parents (the scroll area)
    assert value(w) == before and not w.hasFocus()
    w.setFocus()
    QApplication.processEvents()
    assert w.hasFocus()
    assert send_wheel(w, up=False)  # focused: the wheel works as before
    assert value(w) != before


def test_unfocused_value_widgets_in_a_scroll_area_ignore_the_wheel(panel):
    area, inner, lay, widgets, edit = panel
    for w in widgets:
        check_guarded(w, edit)


def test_widgets_made_later_are_guarded_when_they_appear(panel, qtbot):
    """As a model's per-mode sliders: made and added after the panel was shown, some in
    a row widget of their own (nested), guarded once shown."""
    area, inner, lay, widgets, edit = panel
    row = QWidget()
    row_lay = QVBoxLayout(row)
    later = make_values()
    for w in later[:2]:
        row_lay.addWidget(w)
    lay.insertWidget(0, row)
    for w in later[2:]:
        lay.insertWidget(0, w)
    QApplication.processEvents()
    qtbot.waitUntil(lambda: all(w.isVisible() for w in later), timeout=2000)
    for w in later:
        check_guarded(w, edit)
    # and one added to a row that was already shown
    late = QSlider(Qt.Orientation.Horizontal)
    late.setRange(-10, 10)
    row_lay.addWidget(late)
    qtbot.waitUntil(late.isVisible, timeout=2000)
    check_guarded(late, edit)


def test_widgets_made_before_the_guard_are_guarded(qtbot):
    """Widgets that exist (shown) when the guard is installed are guarded too (the style
    change re-polishes them); installing again changes nothing."""
    area, _, _, widgets, edit = scroll_panel(qtbot)  # (the area kept: it owns them)
    g = install_wheel_guard()
    assert install_wheel_guard() is g
    QApplication.processEvents()
    for w in widgets:
        check_guarded(w, edit)


def test_scroll_bars_and_widgets_outside_scroll_areas_keep_the_wheel(panel, qtbot):
    area, inner, lay, widgets, edit = panel
    bar = area.verticalScrollBar()
    assert bar.maximum() > 0
    edit.setFocus()
    before = bar.value()
    assert send_wheel(bar, up=False)
    assert bar.value() > before  # a scroll bar is a slider too, but it scrolls
    # a value widget in a plain window (no scroll area): no reason to hold the wheel back
    free = QWidget()
    free_lay = QVBoxLayout(free)
    free_values = make_values()
    for w in free_values:
        free_lay.addWidget(w)
    other = QLineEdit()
    free_lay.addWidget(other)
    qtbot.addWidget(free)
    free.show()
    qtbot.waitExposed(free)
    other.setFocus()
    QApplication.processEvents()
    for w in free_values:
        before = value(w)
        assert send_wheel(w, up=False)
        assert value(w) != before


def test_every_value_widget_of_the_parameters_panel_is_guarded(session_window):
    """In the main window: every value widget of the Parameters panel (its per-mode
    sliders are made when the session's model arrives) ignores an unfocused wheel."""
    w = session_window
    w.docks["Parameters"].raise_()
    QApplication.processEvents()
    panel = w.panels["Parameters"]
    found = [
        x
        for cls in (QSlider, QSpinBox, QDoubleSpinBox, QComboBox)
        for x in panel.findChildren(cls)
        if x.isVisible() and x.isEnabled()
    ]
    assert len(found) > 10  # the per-mode sliders are among them
    rows = panel.mode_rows["shape"]
    assert any(r.offset in found for r in rows)
    w.panels["Export"].setFocus()
    QApplication.processEvents()
    doc_before = w.document.manipulation
    for x in found:
        assert x.focusPolicy() == Qt.FocusPolicy.StrongFocus
        before = value(x)
        assert not send_wheel(x, up=False) and not send_wheel(x, up=True)
        assert value(x) == before
    assert w.document.manipulation == doc_before
