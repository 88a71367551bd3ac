"""`dnctl dataset info/preview` and `dnctl perception debug` on small files."""
from __future__ import annotations

import json

import cv2
import numpy as np

import dataclasses

import pytest

from model.recording_format import LOG_FILE, MAGIC, CloseSummary, RecordLayout
from model.recording_metadata import RecordingMetadata
from model.recording_writer import DatasetWriter
from tests.test_dataset import S, make_record, write
from tests.test_perception import camera_image
from tools.cli import main


def test_info_text_and_json(tmp_path, capsys):
    write(tmp_path / "rec", [0, 1, 2, 3, 8, 9], metadata=RecordingMetadata(source="rod"))
    assert main(["dataset", "info", str(tmp_path / "rec")]) == 0
    text = capsys.readouterr().out
    assert "frames        6" in text and "gaps          1 (4 frames missing" in text
    assert "max |tau|" in text and "closed cleanly, intact" in text
    assert main(["dataset", "info", str(tmp_path / "rec"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 6 and info["gaps"] == 1 and info["source"] == "rod"
    assert info["max_abs_tau"] == [0.03, 0.03] and info["max_abs_dtau"] == [0.01, 0.01]
    assert info["integrity"]["closed_cleanly"] is True


@pytest.mark.parametrize("captured, shown", [(True, "captured (dnctl capture-background)"),
                                             (False, "none captured: the images were made against a uniform"),
                                             (None, "not said")])
def test_info_says_whether_a_background_was_captured(tmp_path, capsys, captured, shown):
    write(tmp_path / "rec", range(4), metadata=RecordingMetadata(source="hardware", background_captured=captured))
    assert main(["dataset", "info", str(tmp_path / "rec")]) == 0
    assert f"background    {shown}" in capsys.readouterr().out
    assert main(["dataset", "info", str(tmp_path / "rec"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["background_captured"] is captured


def test_info_shows_the_planned_frames_and_the_error_that_ended_a_recording(tmp_path, capsys):
    writer = write(tmp_path / "rec", range(84), metadata=RecordingMetadata(source="rod", frames_planned=1800),
                   close=False)
    writer.close(CloseSummary(dropped=2, gaps=0, error="frames.log: only 8656 of 24668 bytes written (disk full?)",
                              submitted=86))
    assert main(["dataset", "info", str(tmp_path / "rec")]) == 0
    text = capsys.readouterr().out
    assert "frames        84 of 1800 planned" in text and "closed cleanly, intact" in text
    assert "writer error  frames.log: only 8656 of 24668 bytes written (disk full?)" in text
    assert "dropped       2 (not written" in text
    # older recordings say nothing of a plan
    write(tmp_path / "old", range(3), metadata=RecordingMetadata(source="rod"))
    assert main(["dataset", "info", str(tmp_path / "old")]) == 0
    text = capsys.readouterr().out
    assert "frames        3   duration" in text and "writer error" not in text
    meta = json.loads((tmp_path / "old" / "meta.json").read_text())
    (tmp_path / "old" / "meta.json").write_text(json.dumps({**meta, "metadata": {"source": "rod", "seed": "x"}}))
    assert main(["dataset", "info", str(tmp_path / "old")]) == 0
    assert "metadata      metadata seed is 'x', not an integer (left unset; `dnctl train` refuses the recording)" \
        in capsys.readouterr().out


def test_info_reports_a_truncation(tmp_path, capsys):
    write(tmp_path / "rec", range(5), close=False)._release()
    with open(tmp_path / "rec" / LOG_FILE, "ab") as handle:
        handle.write(MAGIC + b"\x01" * 100)
    assert main(["dataset", "info", str(tmp_path / "rec"), "--json"]) == 0
    integrity = json.loads(capsys.readouterr().out)["integrity"]
    assert integrity["closed_cleanly"] is False and integrity["repaired"] is True
    assert integrity["torn_bytes"] == 104 and "not closed cleanly" in integrity["description"]
    assert main(["dataset", "info", str(tmp_path / "rec")]) == 0
    assert "repaired on" in capsys.readouterr().out


def test_info_of_a_non_recording_is_a_clear_error(tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path)]) == 2
    assert "not a dnctl recording" in capsys.readouterr().err


def test_the_folder_record_out_wrote_into_names_its_recordings(tmp_path, capsys):
    write(tmp_path / "rod-20261223-101500", range(3))
    assert main(["dataset", "info", str(tmp_path)]) == 2
    assert "it holds the recording(s) rod-20261223-101500: give one of them" in capsys.readouterr().err


def test_train_on_a_folder_that_is_no_recording_says_so_not_that_out_lies_inside_it(tmp_path, capsys):
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err
    assert "not a dnctl recording" in err and "inside the recording" not in err


def test_preview_writes_a_png(tmp_path, capsys):
    write(tmp_path / "rec", range(30), depth=True)
    out = tmp_path / "sheet.png"
    assert main(["dataset", "preview", str(tmp_path / "rec"), "--out", str(out), "--frames", "5"]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 200 and image.shape[1] > 400
    capsys.readouterr()
    assert main(["dataset", "preview", str(tmp_path / "rec"), "--out", str(tmp_path / "sheet2")]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {tmp_path / 'sheet2.png'}: ")  # the name matplotlib gives it
    assert (tmp_path / "sheet2.png").is_file() and not (tmp_path / "sheet2").exists()


def test_perception_debug_strip(tmp_path, capsys):
    frame, previous = tmp_path / "frame.png", tmp_path / "prev.png"
    cv2.imwrite(str(frame), camera_image(disc=(32, 30, 6)))
    cv2.imwrite(str(previous), camera_image(disc=(30, 30, 6)))
    out = tmp_path / "strip.png"
    assert main(["perception", "debug", str(frame), "--previous", str(previous), "--out", str(out)]) == 0
    assert "9 stages" in capsys.readouterr().out
    strip = cv2.imread(str(out))
    assert strip.shape[0] == 192 + 22 and strip.shape[1] > 9 * 192
    background = tmp_path / "bg.png"
    cv2.imwrite(str(background), camera_image())
    assert main(["perception", "debug", str(frame), "--background", str(background), "--out", str(out)]) == 0
    assert "background: captured" in capsys.readouterr().out
    (tmp_path / "bad.png").write_bytes(b"not an image")
    assert main(["perception", "debug", str(tmp_path / "bad.png"), "--out", str(out)]) == 2
    assert "bad.png: not a PNG file" in capsys.readouterr().err
    assert np.any(cv2.imread(str(out)))


def test_perception_debug_reads_images_as_set_target_does(tmp_path, capsys):
    """A PNG set_target refuses is refused here too, with its reason, and nothing is written."""
    out = tmp_path / "strip.png"
    rgba = np.dstack([camera_image(disc=(32, 30, 6)), np.full((480, 640), 255, np.uint8)])
    rgba[0, 0, 3] = 0
    ok, sixteen = cv2.imencode(".png", np.zeros((480, 640), np.uint16))
    ok, jpeg = cv2.imencode(".jpg", camera_image(disc=(32, 30, 6)))
    for name, data, reason in [("rgba.png", cv2.imencode(".png", rgba)[1].tobytes(), "transparent pixels"),
                               ("deep.png", sixteen.tobytes(), "16 bits per sample"),
                               ("photo.jpg", jpeg.tobytes(), "not a PNG file")]:
        (tmp_path / name).write_bytes(data)
        assert main(["perception", "debug", str(tmp_path / name), "--out", str(out)]) == 2
        assert f"{name}: " in (err := capsys.readouterr().err) and reason in err
        assert not out.exists()
    grey = tmp_path / "grey.png"  # a grey camera frame is read as the set_target path reads it
    cv2.imwrite(str(grey), cv2.cvtColor(camera_image(disc=(32, 30, 6)), cv2.COLOR_BGR2GRAY))
    assert main(["perception", "debug", str(grey), "--out", str(out)]) == 0 and out.exists()


def test_info_reports_records_lost_after_a_clean_close(tmp_path, capsys):
    write(tmp_path / "rec", range(8))  # closed.json counts 8
    (tmp_path / "rec" / LOG_FILE).write_bytes(b"")
    assert main(["dataset", "info", str(tmp_path / "rec")]) == 0
    text = capsys.readouterr().out
    assert "8 of the records closed.json counts are missing from the log" in text and "intact" not in text


def _strict_json(text: str):
    def refuse(constant):
        pytest.fail(f"not JSON: a bare {constant}")
    return json.loads(text, parse_constant=refuse)


def test_info_names_nan_values_that_train_refuses_and_json_stays_json(tmp_path, capsys):
    # whole records with a valid CRC, written with a NaN time (frame 3) and a NaN command (frames 4, 5)
    writer = DatasetWriter(tmp_path / "rec", RecordLayout(num_actuators=2, size=S, use_depth=False),
                           RecordingMetadata(source="rod", tau_max=(0.2, 0.2), rate_hz=30.0)).open()
    for i in range(8):
        record = make_record(i)
        if i == 3:
            record = dataclasses.replace(record, timestamp=float("nan"))
        if i in (4, 5):
            record = dataclasses.replace(record, command=np.array([np.nan, 0.0]))
        writer.append(record, dropped=0)
    writer.close(CloseSummary(dropped=0, gaps=0, error="", submitted=8))
    assert main(["dataset", "info", str(tmp_path / "rec")]) == 0
    text = capsys.readouterr().out
    assert "not finite    timestamp is not finite (NaN or inf) in 1 frame(s), the first at frame_index 3" in text
    assert "not finite    command is not finite (NaN or inf) in 2 frame(s), the first at frame_index 4" in text
    assert "intact" not in text and "NaN or inf in timestamp (1 frame(s)), command (2 frame(s))" in text
    assert "duration 0.27 s   rate 30.00 Hz" in text  # from the finite times, 0 .. 7/30 s
    assert main(["dataset", "info", str(tmp_path / "rec"), "--json"]) == 0
    info = _strict_json(capsys.readouterr().out)
    assert info["non_finite"] == [{"field": "timestamp", "frames": 1, "first_frame_index": 3},
                                  {"field": "command", "frames": 2, "first_frame_index": 4}]
    assert info["max_abs_tau"][0] is None and info["max_abs_tau"][1] == 0.06  # NaN is null
    assert "dnctl train` refuses" in info["integrity"]["description"]
    assert main(["train", str(tmp_path / "rec"), "--out", str(tmp_path / "m.pt")]) == 2
    assert "timestamp is not finite (NaN or inf) in 1 frame(s), the first at frame_index 3" in \
        capsys.readouterr().err
