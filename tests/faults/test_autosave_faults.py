"""An autosave folder that cannot be written does not stop the session: the failure is
reported (naming the folder) and the next tick tries again."""

from __future__ import annotations

from studio.core.template import delaunay_template
from studio.document import Autosaver, Document
from studio.errors import FileWriteError
from tests.document.conftest import MEAN, FakeClock


def test_unwritable_autosave_folder_is_reported_then_retried(tmp_path):
    clock = FakeClock()
    doc = Document(delaunay_template(MEAN, name="seven"), clock=clock)
    folder = tmp_path / "autosave"
    folder.write_text("a file where the folder should be")
    errors = []
    saver = Autosaver(doc, folder, interval_s=0, session_id="s", clock=clock,
                      on_error=errors.append)  # fmt: skip
    assert isinstance(saver.last_error, FileWriteError) and errors == [saver.last_error]
    assert str(saver.last_error).startswith(str(folder))
    doc.add_clip(tmp_path / "v.mp4")
    assert saver.tick() and saver.flush(10)
    assert isinstance(saver.last_error, FileWriteError) and len(errors) == 2
    folder.unlink()
    assert saver.tick() and saver.flush(10)  # the folder can be made now
    assert saver.last_error is None and saver.json_path.exists() and saver.lock_path.exists()
    saver.close()
    assert not saver.json_path.exists() and not saver.lock_path.exists()
