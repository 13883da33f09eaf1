"""The one resume format: a state is continued only for the same inputs and options."""

import json

import pytest

from jaxchain.resume import Fingerprint, ResumeState, StaleStateError, file_digest


def _inputs(tmp_path, text="a,b\n1,2\n"):
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    (data / "runs.csv").write_text(text)
    return data


def test_saved_steps_are_resumed_with_the_same_inputs(tmp_path):
    data = _inputs(tmp_path)
    fp = Fingerprint.of("fit-friction", files={"dataset": data}, options={"starts": 25})
    state = ResumeState(tmp_path / "s.json", fp)
    state["grid"] = {"loss": [1.0, 2.0]}
    again = ResumeState(tmp_path / "s.json", Fingerprint.of("fit-friction", files={"dataset": data},
                                                             options={"starts": 25}))
    assert again.resumed and again["grid"] == {"loss": [1.0, 2.0]}
    again.finish()
    assert not (tmp_path / "s.json").exists()


def test_other_data_or_options_are_refused_naming_what_differs(tmp_path):
    data = _inputs(tmp_path)
    ResumeState(tmp_path / "s.json", Fingerprint.of("close-loop", files={"dataset": data},
                                                     options={"starts": 25}))["x"] = 1
    with pytest.raises(StaleStateError, match=r"option starts 25 → 9"):
        ResumeState(tmp_path / "s.json", Fingerprint.of("close-loop", files={"dataset": data},
                                                         options={"starts": 9}))
    _inputs(tmp_path, "a,b\n1,3\n")
    with pytest.raises(StaleStateError, match="input dataset changed"):
        ResumeState(tmp_path / "s.json", Fingerprint.of("close-loop", files={"dataset": data},
                                                         options={"starts": 25}))
    fresh = ResumeState(tmp_path / "s.json", Fingerprint.of("close-loop", files={"dataset": data},
                                                             options={"starts": 25}), restart=True)
    assert not fresh.resumed and len(fresh) == 0


def test_a_file_that_is_no_state_is_refused(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"done": [1]}))
    with pytest.raises(StaleStateError, match="not a jaxchain resume state"):
        ResumeState(tmp_path / "s.json", Fingerprint.of("sweep"))


def test_folder_digest_sees_names_and_contents(tmp_path):
    data = _inputs(tmp_path)
    before = file_digest(data)
    (data / "runs.csv").rename(data / "other.csv")
    assert file_digest(data) != before


def test_hidden_files_do_not_change_a_folder_digest(tmp_path):
    data = _inputs(tmp_path)
    before = file_digest(data)
    (data / "out").mkdir()
    (data / "out" / ".close_loop_state.json").write_text("{}")
    (data / ".cache").mkdir()
    (data / ".cache" / "x").write_text("1")
    assert file_digest(data) == before
