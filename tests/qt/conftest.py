"""The Qt test fixtures (docs/dev/QT_SPEC.md): ``ctx``, ``window`` (the one MainWindow every
panel test goes through), ``demo_clip_path`` / ``demo_clip``, and ``stub_demo``.

Everything runs offscreen (QT_QPA_PLATFORM=offscreen). The window's settings and autosaves
go to temporary folders, message boxes are never shown: errors are collected in
``window.errors`` and every question the window asks is answered from ``window.answers``
(a test that does not expect a question fails if one is asked).
"""

from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _isolated_qt_settings(tmp_path_factory):
    """No test writes the user's QSettings."""
    from PySide6.QtCore import QSettings

    d = tmp_path_factory.mktemp("qsettings")
    for scope in (QSettings.Scope.UserScope, QSettings.Scope.SystemScope):
        QSettings.setPath(QSettings.Format.IniFormat, scope, str(d))
        QSettings.setPath(QSettings.Format.NativeFormat, scope, str(d))
    yield


@pytest.fixture(autouse=True)
def _gc_in_the_gui_thread(qapp):
    """As in the studio (studio/qt/app.py): garbage cycles are collected in the GUI thread
    only, never in a job's worker thread; automatic collection is back after each test."""
    from studio.qt.gc_guard import GuiThreadCollector

    collector = GuiThreadCollector(parent=qapp)
    yield collector
    collector.close()
    collector.deleteLater()


@pytest.fixture(scope="session")
def demo_clip_files(tmp_path_factory):
    """(path, DemoClip): the astronaut clip, 40 frames, with the exact landmarks."""
    from tests.qt.demo_stub import write_demo_clip

    path = tmp_path_factory.mktemp("demo_clip") / "astronaut.mp4"
    clip = write_demo_clip(path)
    return path, clip


@pytest.fixture(scope="session")
def demo_clip_path(demo_clip_files):
    """A small generated video (40 frames of the talking astronaut, 384x384)."""
    return demo_clip_files[0]


@pytest.fixture(scope="session")
def demo_clip(demo_clip_files):
    """The DemoClip of ``demo_clip_path``: ``.points`` (n_frames, 68, 2) exact landmarks."""
    return demo_clip_files[1]


@pytest.fixture
def ctx(qapp):
    from studio.document import Document
    from studio.qt.context import StudioContext

    c = StudioContext(Document(), show_dialogs=False)
    yield c
    c.jobs.cancel_all()
    c.jobs.wait_all(30.0)
    c.close_videos()


@pytest.fixture
def window(ctx, qtbot, tmp_path):
    from PySide6.QtCore import QSettings

    from studio.qt.main_window import MainWindow

    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    w = MainWindow(ctx, autosave_dir=tmp_path / "autosave", settings=settings)
    w.errors = []
    ctx.error_reported.connect(lambda title, msg, details: w.errors.append((title, msg)))
    w.answers = []

    def ask(title, text, buttons, default=None, informative=""):
        assert w.answers, f"unexpected question: {title}: {text}"
        return w.answers.pop(0)

    w.ask = ask
    w.show()  # (not qtbot.addWidget: its teardown closes the window before ours runs)
    qtbot.waitExposed(w)
    yield w
    from PySide6.QtWidgets import QMessageBox

    w.ask = lambda *a, **k: QMessageBox.StandardButton.Discard  # closing: drop changes
    w.close()
    ctx.jobs.wait_all(30.0)
    w.deleteLater()


@pytest.fixture(scope="session")
def stub_demo_dir(tmp_path_factory):
    """A stub demo session, made once (see tests/qt/demo_stub.py)."""
    from tests.qt.demo_stub import make_stub_demo

    d = tmp_path_factory.mktemp("demo")
    make_stub_demo(d)
    return d


@pytest.fixture
def stub_demo(monkeypatch, stub_demo_dir):
    """``studio.pipeline.demo.make_demo`` and ``default_demo_dir`` replaced by the stub."""
    import studio.pipeline.demo as demo
    from tests.qt.demo_stub import make_stub_demo

    monkeypatch.setattr(demo, "make_demo", make_stub_demo, raising=False)
    monkeypatch.setattr(demo, "default_demo_dir", lambda: stub_demo_dir)
    return stub_demo_dir


@pytest.fixture(scope="session")
def preview_data(tmp_path_factory):
    """The tracking/parameters/export panel tests' clip, models A and B (made once; see
    tests/qt/preview_data.py). Tests read it and never change it."""
    from tests.qt.preview_data import make_preview_data

    return make_preview_data(tmp_path_factory.mktemp("preview"))


@pytest.fixture
def panel_ctx(qtbot, preview_data):
    """A StudioContext over a document holding ``preview_data``'s clip, models and track."""
    from tests.qt.preview_data import studio_context

    yield from studio_context(preview_data)


@pytest.fixture
def session_window(qtbot, preview_data, tmp_path):
    """A main window over a session holding ``preview_data``'s clip, models A and B and a
    track, saved state (clean). Questions fail the test."""
    from PySide6.QtWidgets import QApplication

    from tests.qt.preview_data import close_main_window, session_main_window

    w = session_main_window(preview_data, tmp_path, "session-window.ini")
    w.errors = []
    w.ctx.error_reported.connect(lambda title, msg, details: w.errors.append((title, msg)))
    w.ask = lambda *a, **k: pytest.fail(f"unexpected question: {a[:2]}")
    w.show()
    qtbot.waitExposed(w)
    QApplication.processEvents()
    yield w
    close_main_window(w)
