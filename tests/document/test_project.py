"""Project files: round trip, relative paths, atomic and crash-safe saves, damaged and newer
files, and the version-1 fixture."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from studio.document import Document, load_project, save_project
from studio.document import project as proj
from studio.errors import ProjectFileError

from .conftest import MEAN, assert_same_session, populate, view_state

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture
def session(doc, tmp_path):
    return populate(doc, tmp_path)


def files_of(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_project_paths():
    j, n = Path("/p/a.studio.json"), Path("/p/a.studio.npz")
    for given in ("/p/a.studio.json", "/p/a.studio.npz", "/p/a.studio", "/p/a"):
        assert proj.project_paths(given) == (j, n)
    assert proj.project_paths("/d/s1.autosave.json")[1] == Path("/d/s1.autosave.npz")


def test_save_load_round_trip(session, tmp_path):
    doc = session
    out = tmp_path / "proj" / "study"
    path = save_project(doc, out)
    assert path == tmp_path / "proj" / "study.studio.json" and doc.path == path
    assert not doc.dirty
    back = load_project(path)
    assert_same_session(doc, back)
    assert view_state(back) == view_state(doc)
    assert not back.dirty and back.path == path and not back.undo_stack.can_undo
    # the partially labelled frame keeps its NaN points; tracks keep their lost frame
    a = doc.clip_ids[0]
    assert np.isnan(back.get_landmarks(a, 7)[[2, 5]]).all()
    assert np.isnan(back.tracks[a].points[1]).all() and not back.tracks[a].success[1]
    assert back.tracks[a].model == "alice-aam"
    assert back.template.fingerprint() == doc.template.fingerprint()
    # arrays come back read-only like the document's own
    with pytest.raises(ValueError):
        back.get_landmarks(a, 0)[0, 0] = 0


def test_paths_are_stored_relative_and_the_folder_can_move(session, tmp_path):
    root = tmp_path / "study"
    save_project(session, tmp_path / "study.studio.json")  # beside videos/ and models/
    meta = json.loads((tmp_path / "study.studio.json").read_text())
    assert [c["path"] for c in meta["clips"]] == ["videos/alice happy.mp4", "videos/bob.mp4"]
    assert meta["models"][0]["path"] == "models/alice.aam.json"
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    for name in ("study.studio.json", "study.studio.npz"):
        shutil.move(tmp_path / name, moved / name)
    back = load_project(moved / "study.studio.json")
    assert back.clips[0].path == moved / "videos" / "alice happy.mp4"
    assert back.models["bob-aam"].path == moved / "models" / "bob.aam.json"
    assert not root.exists()


def test_saving_again_without_changes_keeps_the_arrays_file(session, tmp_path):
    path = save_project(session, tmp_path / "s")
    npz = tmp_path / "s.studio.npz"
    first = npz.read_bytes()
    os.utime(npz, (1, 1))
    session.set_manipulation(shape_gain=0.75)  # JSON-only change
    save_project(session)
    assert npz.stat().st_mtime == 1 and npz.read_bytes() == first
    assert load_project(path).manipulation.shape_gain == 0.75
    assert sorted(files_of(tmp_path)) == ["s.studio.json", "s.studio.npz"]


def test_a_failed_save_leaves_the_old_project_whole(session, tmp_path, monkeypatch):
    path = save_project(session, tmp_path / "s")
    old = files_of(tmp_path)
    a = session.clip_ids[0]
    session.set_landmarks(a, 0, MEAN * 3)  # the arrays change
    real_replace = os.replace

    for target in (".studio.npz", ".studio.json"):  # failing on the arrays, then the JSON

        def failing_replace(src, dst, _target=target):
            # the atomic write's final rename of its temporary file fails
            if str(dst).endswith(_target) and Path(src).name.startswith("."):
                raise OSError(28, "No space left on device")
            return real_replace(src, dst)

        monkeypatch.setattr(os, "replace", failing_replace)
        with pytest.raises(OSError, match="No space"):
            save_project(session)
        monkeypatch.setattr(os, "replace", real_replace)
        assert files_of(tmp_path) == old, target  # no temporary files, no .bak left
        back = load_project(path)
        assert np.array_equal(back.get_landmarks(a, 0), MEAN + 1.0)
        assert session.dirty  # still unsaved


def test_a_crash_between_the_two_files_opens_as_the_previous_save(session, tmp_path):
    """Reproduce the files a hard crash leaves at each step of a save; each opens."""
    path = save_project(session, tmp_path / "s")
    j, n = proj.project_paths(path)
    bak = n.with_name(n.name + ".bak")
    j0, n0 = j.read_bytes(), n.read_bytes()
    a = session.clip_ids[0]
    session.set_landmarks(a, 0, MEAN * 3)
    save_project(session)
    n1 = n.read_bytes()
    # crashed after moving the old arrays aside: old JSON, no .npz, the old arrays as .bak
    n.unlink()
    j.write_bytes(j0)
    bak.write_bytes(n0)
    assert np.array_equal(load_project(path).get_landmarks(a, 0), MEAN + 1.0)
    # crashed after writing the new arrays, before the JSON
    n.write_bytes(n1)
    assert np.array_equal(load_project(path).get_landmarks(a, 0), MEAN + 1.0)
    assert bak.exists()  # opening never changes files
    # the next save repairs everything
    save_project(session)
    assert not bak.exists()
    assert np.array_equal(load_project(path).get_landmarks(a, 0), MEAN * 3)
    # and a crash during a save that follows a crashed one still keeps a loadable pair
    j.write_bytes(j0)
    n.write_bytes(n1)
    bak.write_bytes(n0)  # state: old JSON, debris .npz, its arrays in .bak
    session.set_landmarks(a, 0, MEAN * 4)

    def crash(*args):
        raise KeyboardInterrupt

    real = proj._write_json
    proj._write_json = crash
    try:
        with pytest.raises(KeyboardInterrupt):
            save_project(session)
    finally:
        proj._write_json = real
    assert np.array_equal(load_project(path).get_landmarks(a, 0), MEAN + 1.0)


def damage_cases(path: Path):
    """(description, mutate(json_path, npz_path), expected message, file named)."""
    j, n = proj.project_paths(path)

    def edit(fn):
        def mutate():
            meta = json.loads(j.read_text())
            fn(meta)
            j.write_text(json.dumps(meta))

        return mutate

    other = n.with_name("other.npz")
    return [
        (
            "bad JSON",
            lambda: j.write_text('{"format": "studio-project",\n "version": 1,,}'),
            "line 2: not valid JSON",
            j,
        ),
        (
            "not a project",
            lambda: j.write_text('{"format": "studio-model"}'),
            "not a Stimulus Studio project",
            j,
        ),
        ("a list", lambda: j.write_text("[1, 2]"), "not a Stimulus Studio project", j),
        (
            "newer",
            edit(lambda m: m.update(version=proj.PROJECT_VERSION + 1)),
            f"version {proj.PROJECT_VERSION + 1}, newer than",
            j,
        ),
        ("version text", edit(lambda m: m.update(version="1")), "version '1' is not a number", j),
        ("no clips", edit(lambda m: m.pop("clips")), "missing the key 'clips'", j),
        (
            "no fps",
            edit(lambda m: m["clips"][0].pop("fps")),
            "missing the key 'fps' in clips[0]",
            j,
        ),
        ("bad fps", edit(lambda m: m["clips"][1].update(fps=-1)), "clips[1]: fps must be > 0", j),
        (
            "bad gain",
            edit(lambda m: m["manipulation"].update(transfer_mode="swap")),
            "manipulation: transfer_mode",
            j,
        ),
        (
            "bad template",
            edit(lambda m: m["template"].update(triangles=[[0, 1, 99]])),
            "triangle index out of range",
            j,
        ),
        (
            "track of no clip",
            edit(lambda m: m["tracks"][0].update(clip_id="zz")),
            "tracks[0]: no clip 'zz'",
            j,
        ),
        (
            "count",
            edit(lambda m: m["clips"][0].update(n_labelled=5)),
            "says 5 labelled frames but the arrays hold 2",
            j,
        ),
        ("missing npz", lambda: n.rename(other), "arrays file s.studio.npz is missing", j),
        ("other npz", lambda: n.write_bytes(other_npz_bytes()), "does not match s.studio.json", n),
        ("truncated npz", lambda: n.write_bytes(n.read_bytes()[:100]), "SHA-256 differs", n),
    ]


def other_npz_bytes() -> bytes:
    return proj._npz_bytes({"x": np.zeros(3)})


def test_damaged_files_name_the_file_and_the_problem_and_stay_untouched(session, tmp_path):
    path = save_project(session, tmp_path / "s")
    pristine = files_of(tmp_path)
    for name, mutate, message, named in damage_cases(path):
        for p in tmp_path.iterdir():
            p.unlink()
        for k, v in pristine.items():
            (tmp_path / k).write_bytes(v)
        mutate()
        before = files_of(tmp_path)
        with pytest.raises(ProjectFileError) as info:
            load_project(path)
        assert message in str(info.value), f"{name}: {info.value}"
        assert str(named) in str(info.value) and info.value.path == named, name
        assert files_of(tmp_path) == before, f"{name}: opening changed the files"


def test_pickled_or_reshaped_arrays_are_refused(session, tmp_path):
    path = save_project(session, tmp_path / "s")
    j, n = proj.project_paths(path)

    def rewrite_arrays(arrays: dict, pickled: bool = False) -> None:
        if pickled:  # a hand-made .npz with an object array (what np.save does with pickle)
            import io
            import zipfile

            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as zf:
                for k, v in arrays.items():
                    with zf.open(f"{k}.npy", "w") as f:
                        np.lib.format.write_array(f, v, allow_pickle=True)
            data = buf.getvalue()
        else:
            data = proj._npz_bytes(arrays)
        n.write_bytes(data)
        meta = json.loads(j.read_text())
        meta["arrays"]["sha256"] = proj._sha256(data)  # a consistent but hostile pair
        j.write_text(json.dumps(meta))

    with np.load(n) as z:
        arrays = {k: z[k] for k in z.files}
    bad = dict(arrays)
    bad["clip0.frames"] = np.array([{"run": "code"}, 1], dtype=object)
    rewrite_arrays(bad, pickled=True)
    with pytest.raises(ProjectFileError, match="object array .*never loaded") as info:
        load_project(path)
    assert info.value.path == n
    bad = dict(arrays)
    bad["track0.points"] = arrays["track0.points"][:, :3]
    rewrite_arrays(bad)
    with pytest.raises(ProjectFileError, match=r"'track0.points' has shape \(10, 3, 2\)"):
        load_project(path)
    bad = dict(arrays)
    del bad["clip1.points"]
    rewrite_arrays(bad)
    with pytest.raises(ProjectFileError, match="'clip1.points' is missing"):
        load_project(path)


def test_a_missing_project_file(tmp_path):
    with pytest.raises(ProjectFileError, match="no such project file") as info:
        load_project(tmp_path / "nope.studio.json")
    assert info.value.path == tmp_path / "nope.studio.json"


def test_save_needs_a_path(doc):
    with pytest.raises(ValueError, match="no project path"):
        save_project(doc)


def test_stale_view_state_is_dropped_not_an_error(session, tmp_path):
    path = save_project(session, tmp_path / "s")
    meta = json.loads(path.read_text())
    meta["view"] = {"current_clip": "gone", "current_model": 3, "selection": [1, 99, "x"]}
    path.write_text(json.dumps(meta))
    back = load_project(path)
    assert view_state(back) == (None, 0, None, (1,))


def test_version_2_keeps_the_ramp_start_a_joint_radius_and_lost_frames(session, tmp_path):
    session.set_manipulation(ramp=(0.5, 1.5, 2.0, 1.25), joint_limit=2.5)
    path = save_project(session, tmp_path / "s.studio.json")
    meta = json.loads(path.read_text())
    assert meta["version"] == proj.PROJECT_VERSION == 3
    assert meta["manipulation"]["ramp"] == {
        "from_gain": 0.5,
        "to_gain": 1.5,
        "duration_s": 2.0,
        "start_s": 1.25,
    }
    assert meta["manipulation"]["joint_limit"] == 2.5
    back = load_project(path)
    assert back.manipulation == session.manipulation
    assert back.manipulation.ramp.value(1.25) == 0.5 and back.manipulation.joint_limit == 2.5
    (cid,) = back.tracks
    tr = back.tracks[cid]
    assert tr == session.tracks[cid] and tr.lost[1] and np.isnan(tr.pose[1]).all()


def test_loads_the_version_1_fixture():
    """A project written by format version 1 (tests/document/fixtures/make_v1_fixture.py)."""
    path = FIXTURES / "v1" / "session.studio.json"
    doc = load_project(path)
    assert isinstance(doc, Document) and not doc.dirty
    t = doc.template
    assert t.name == "square5" and t.point_names == ("tl", "tr", "br", "bl", "centre")
    assert np.array_equal(t.triangles, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    assert [(c.id, c.person, c.fps, c.n_frames) for c in doc.clips] == [
        ("alice1", "alice", 25.0, 6),
        ("bob1", "bob", 30.0, 4),
    ]
    assert doc.clip("alice1").path == FIXTURES / "v1" / "videos" / "alice.mp4"
    assert doc.people == ("alice", "bob")
    square = np.array([[10.0, 10], [20, 10], [20, 20], [10, 20], [15, 15]])
    assert doc.labelled_frames("alice1") == (0, 3) and doc.labelled_frames("bob1") == ()
    assert np.array_equal(doc.get_landmarks("alice1", 0), square)
    partial = doc.get_landmarks("alice1", 3)
    assert np.array_equal(partial[:4], square[:4] + 1) and np.isnan(partial[4]).all()
    m = doc.models["alice-aam"]
    assert m.person == "alice" and m.path == FIXTURES / "v1" / "models" / "alice.aam.json"
    tr = doc.tracks["alice1"]
    assert tr.model == "alice-aam" and tr.n_frames == 6
    assert np.array_equal(tr.points[5], square + 2.5) and np.isnan(tr.points[2]).all()
    assert tr.success.tolist() == [True, True, False, True, True, True]
    assert np.array_equal(tr.residual, np.arange(6) / 10)
    # the file holds numbers in the lost frame's rows; they are read as NaN (no fit)
    sp, ap, pose = (
        np.arange(12.0).reshape(6, 2),
        -np.arange(18.0).reshape(6, 3),
        np.tile([1.0, 0, 2, 3], (6, 1)),
    )
    for a in (sp, ap, pose):
        a[2] = np.nan
    assert tr.lost.tolist() == [False, False, True, False, False, False]
    assert np.array_equal(tr.shape_params, sp, equal_nan=True)
    assert np.array_equal(tr.appearance_params, ap, equal_nan=True)
    assert np.array_equal(tr.pose, pose, equal_nan=True)
    mp = doc.manipulation
    assert (mp.shape_gain, mp.appearance_gain, mp.pose_gain, mp.limit_sd) == (1.5, 0.5, 1, 3)
    assert (mp.transfer_target, mp.transfer_mode, mp.delay_frames) == ("alice-aam", "map", 2)
    assert (mp.smoothing.min_cutoff, mp.smoothing.beta) == (1.0, 0.007)
    assert (mp.ramp.from_gain, mp.ramp.to_gain, mp.ramp.duration_s) == (0.0, 1.5, 2.0)
    assert np.array_equal(mp.mode_offsets("shape", 3), [0, -2, 0])
    assert np.array_equal(mp.mode_gains("appearance", 2), [0, 1]) and not mp.joint_limit
    # written before gain_reference and limit_mode: what it was made with
    assert (mp.gain_reference, mp.limit_mode) == ("mean", "training")
    assert view_state(doc) == ("alice1", 3, None, (4,))


def test_the_limit_policy_and_gain_reference_are_saved_and_old_files_keep_theirs(session, tmp_path):
    """Version 3 writes both; a version-2 file without them was made about the mean with
    the training-range clamp and reads so; one with gain_reference (written by the first
    gain limits) keeps it, with the limit policy "gain"; a version-3 file without them
    takes the new defaults."""
    session.set_manipulation(limit_mode="training", shape_gain=2.0)
    path = save_project(session, tmp_path / "s.studio.json")
    meta = json.loads(path.read_text())
    assert meta["manipulation"]["limit_mode"] == "training"
    assert meta["manipulation"]["gain_reference"] == "neutral"
    back = load_project(path)
    assert (back.manipulation.limit_mode, back.manipulation.gain_reference) == (
        "training",
        "neutral",
    )

    def load_as(version, **manipulation):
        m = json.loads(path.read_text())
        m["version"] = version
        for k in ("limit_mode", "gain_reference"):
            m["manipulation"].pop(k)
        m["manipulation"].update(manipulation)
        p = tmp_path / f"v{version}-{len(manipulation)}.studio.json"
        p.write_text(json.dumps(m))
        (p.parent / (p.name.removesuffix(".json") + ".npz")).write_bytes(
            (tmp_path / "s.studio.npz").read_bytes()
        )
        mp = load_project(p).manipulation
        assert mp.shape_gain == 2.0
        return mp.gain_reference, mp.limit_mode

    assert load_as(2) == ("mean", "training")
    assert load_as(1) == ("mean", "training")
    assert load_as(2, gain_reference="neutral") == ("neutral", "gain")
    assert load_as(2, gain_reference="mean", limit_mode="gain") == ("mean", "gain")
    assert load_as(3) == ("neutral", "gain")


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
def test_garbage_anywhere_in_the_json_gives_a_project_file_error(session, tmp_path):
    """Replace each value in the JSON, one at a time, by values of other kinds."""
    path = save_project(session, tmp_path / "s")
    meta = json.loads(path.read_text())
    pristine = path.read_text()

    def slots(obj, trail=()):
        items = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in items:
            yield trail + (k,)
            if isinstance(v, (dict, list)) and k != "triangles":
                yield from slots(v, trail + (k,))

    garbage = [None, -1, 1e308, "x", {}, [[1, "a"]]]
    n_errors = 0
    for trail in list(slots(meta))[:400]:
        if trail[0] in ("written_by",) or trail[0] == "view":
            continue  # free text / best-effort view state
        for g in garbage:
            m = json.loads(pristine)
            node = m
            for k in trail[:-1]:
                node = node[k]
            node[trail[-1]] = g
            path.write_text(json.dumps(m))
            try:
                load_project(path)
            except ProjectFileError as e:
                assert e.path is not None and e.path.name.startswith("s.studio")
                n_errors += 1
    assert n_errors > 100
