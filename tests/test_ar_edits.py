"""Rename, delete and undo of AR records (``arthrosplat.ar.edits``): the list operations the viewer's
record list uses, on record files written the way the AR tools write them."""

from __future__ import annotations

import pytest

from arthrosplat.ar.edits import Edit, RecordEditor, apply_edit
from arthrosplat.ar.records import ar_lock, load_list
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import write_json
from arthrosplat.run import RunPaths


def measurement(value: float, created: str) -> dict:
    return {"euclidean": value, "euclidean_sigma": 0.5, "unit": "mm", "created": created}


@pytest.fixture
def paths(tmp_path) -> RunPaths:
    paths = RunPaths(tmp_path / "run")
    paths.ar_dir.mkdir(parents=True)
    write_json(
        paths.ar_dir / "measurements.json", [measurement(1.0, "a"), measurement(2.0, "b"), measurement(3.0, "c")]
    )
    write_json(
        paths.ar_dir / "landmarks.json", [{"name": "tip", "point": [0, 0, 1]}, {"name": "notch", "point": [1, 0, 1]}]
    )
    return paths


def test_apply_edit_adds_replaces_and_deletes_in_place():
    records = [{"name": "a"}, {"name": "b"}]
    assert apply_edit(records, Edit("landmark", None, {"name": "c"}, 1)) == [
        {"name": "a"},
        {"name": "c"},
        {"name": "b"},
    ]
    assert apply_edit(records, Edit("landmark", {"name": "a"}, {"name": "z"}, 0)) == [{"name": "z"}, {"name": "b"}]
    assert apply_edit(records, Edit("landmark", {"name": "b"}, None, 1)) == [{"name": "a"}]
    assert records == [{"name": "a"}, {"name": "b"}], "the input list is not changed"
    with pytest.raises(ArthrosplatError, match="changed or went"):
        apply_edit(records, Edit("landmark", {"name": "gone"}, None, 0))
    with pytest.raises(ArthrosplatError, match="exists already"):
        apply_edit(records, Edit("landmark", {"name": "a"}, {"name": "b"}, 0))


def test_delete_and_rename_with_undo_restore_the_files(paths):
    editor = RecordEditor(paths)
    saved = editor.records("measurement")
    editor.delete("measurement", saved[1])
    assert [r["euclidean"] for r in editor.records("measurement")] == [1.0, 3.0]
    editor.rename("measurement", saved[0], "width")
    editor.rename("landmark", editor.records("landmark")[0], "apex")
    assert [m["name"] for m in editor.records("landmark")] == ["apex", "notch"]
    assert editor.records("measurement")[0]["name"] == "width"
    # Undo, last first: each step gives back exactly the list before it.
    assert editor.undo().kind == "landmark"
    assert [m["name"] for m in editor.records("landmark")] == ["tip", "notch"]
    editor.undo()
    assert "name" not in editor.records("measurement")[0]
    editor.undo()
    assert editor.records("measurement") == saved, "the deleted measurement is back at its place"
    assert editor.undo() is None


def test_undo_keeps_what_another_command_appended(paths):
    editor = RecordEditor(paths)
    editor.delete("measurement", editor.records("measurement")[0])
    on_disk = load_list(paths.ar_dir / "measurements.json", "measurements")
    write_json(paths.ar_dir / "measurements.json", [*on_disk, measurement(9.0, "meanwhile")])
    editor.undo()
    assert [r["euclidean"] for r in editor.records("measurement")] == [1.0, 2.0, 3.0, 9.0]


def test_rename_to_a_taken_or_bad_name_is_refused(paths):
    editor = RecordEditor(paths)
    with pytest.raises(ArthrosplatError, match="exists already"):
        editor.rename("landmark", editor.records("landmark")[0], "notch")
    with pytest.raises(ArthrosplatError, match="name"):
        editor.rename("landmark", editor.records("landmark")[0], "../escape")
    assert [m["name"] for m in editor.records("landmark")] == ["tip", "notch"] and not editor.history


def test_deleted_label_stays_deleted_and_comes_back_on_undo(paths):
    """A label's exported mask folder would bring it back on the next AR lock (records.recover
    completes a commit whose folder holds a label labels.json lacks): deleting it removes the folder."""
    label = {"name": "acl", "color": [255, 0, 0], "gaussians": [1, 2], "revision": 3}
    write_json(paths.ar_dir / "labels.json", [label])
    folder = paths.annotations_dir / "acl"
    folder.mkdir(parents=True)
    write_json(folder / "label.json", {"name": "acl", "label": label})
    editor = RecordEditor(paths)
    editor.delete("label", editor.records("label")[0])
    with ar_lock(paths):  # runs records.recover
        assert load_list(paths.ar_dir / "labels.json", "labels") == []
    assert not paths.annotations_dir.joinpath("acl").exists()
    assert not [p for p in paths.annotations_dir.iterdir()], "no temporary folder is left"
    editor.undo()
    (restored,) = editor.records("label")
    assert restored["gaussians"] == [1, 2] and restored["revision"] > 3
