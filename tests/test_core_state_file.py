"""The state file (service/state_file.py): atomic writes, the safety rule for unreadable files, room for
more fields (the pose, issue 14), systemd's StateDirectory."""

from __future__ import annotations

import json
import os

import pytest

from amrbridge.service.state_file import Persisted, StateFile, default_path


def test_round_trip_and_no_temporary_file_left(tmp_path):
    sf = StateFile(tmp_path / "sub" / "state.json")
    assert sf.load().state.estop is False and sf.load().problem is None  # first start: no file
    sf.save(Persisted(estop=True))
    assert json.loads(sf.path.read_text()) == {"version": 1, "estop": True}
    assert sf.load().state.estop is True
    sf.save(Persisted(estop=False))
    assert sf.load().state.estop is False
    assert os.listdir(sf.path.parent) == ["state.json"]


@pytest.mark.parametrize("content", [b"", b"{", b"\xff\xfe", b"[]", b'{"estop": false}',
                                     b'{"version": 2, "estop": false}', b'{"version": 1, "estop": "no"}',
                                     b'{"version": 1}'])
def test_a_corrupt_or_foreign_file_counts_as_engaged_and_is_named(tmp_path, content):
    path = tmp_path / "state.json"
    path.write_bytes(content)
    loaded = StateFile(path).load()
    assert loaded.state.estop is True and str(path) in loaded.problem


def test_an_unreadable_file_counts_as_engaged(tmp_path):
    path = tmp_path / "state.json"
    path.mkdir()  # reading a folder fails
    loaded = StateFile(path).load()
    assert loaded.state.estop is True and "cannot be read" in loaded.problem


def test_keys_of_a_newer_version_are_kept_on_write(tmp_path):
    path = tmp_path / "state.json"
    path.write_text('{"version": 1, "estop": true, "pose": [1.0, 2.0, 0.5]}')
    sf = StateFile(path)
    loaded = sf.load()
    sf.save(Persisted(estop=False, extra=loaded.state.extra))
    assert json.loads(path.read_text()) == {"version": 1, "estop": False, "pose": [1.0, 2.0, 0.5]}


def test_the_default_path_is_systemds_state_directory(tmp_path):
    assert default_path(None, {}) is None
    assert default_path(None, {"STATE_DIRECTORY": "/var/lib/amrbridge:/var/lib/other"}).as_posix() == \
        "/var/lib/amrbridge/state.json"
    assert default_path(str(tmp_path / "s.json"), {"STATE_DIRECTORY": "/x"}) == tmp_path / "s.json"
