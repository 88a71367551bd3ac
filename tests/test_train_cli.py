"""``dnctl train`` on a short lockstep sim recording, ``dnctl model info``, and the offline recorder."""
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.sim_recording import record_sim
from model.dataset import open_dataset
from model.loading import HardwareSpec, load_model, weights_sha256
from tools.cli import main

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "rod"
    record_sim(path, "rod", 360, seed=3, progress=False)
    return path


def test_offline_recording_is_a_dataset_with_the_applied_command(recording):
    dataset = open_dataset(recording)
    assert len(dataset) == 360 and dataset.segments() == [(0, 360)]
    assert dataset.metadata.source == "rod" and dataset.metadata.tau_max == (0.2,)
    assert dataset.metadata.motors_reverse == (False,)  # the sim's motor turns its own way
    command = np.asarray(dataset.command)
    assert np.abs(command).max() <= 0.2 + 1e-9 and np.abs(command).max() > 0.05
    # the measured torque follows the applied command one cycle later (zero-order hold in the sim)
    assert np.corrcoef(command[:-1, 0], np.asarray(dataset.joint_torque)[1:, 0])[0, 1] > 0.9
    assert np.ptp(np.asarray(dataset.position)) > 0.05  # the rod moved


def test_train_command_exports_a_loadable_model_and_report(recording, tmp_path, capsys):
    out, report = tmp_path / "rod_T5.pt", tmp_path / "report"
    status = main(["train", str(recording), "--horizon", "5", "--out", str(out), "--report", str(report),
                   "--epochs", "2", "--batch-size", "16", "--threads", "1", "--validation-chunk-s", "3",
                   "--set", "train.lr_decay=0.5", "--quiet"])
    assert status == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "held out" in printed and "copy-current" in printed and "trained 2 epochs in" in printed
    # 2 epochs on 12 s predict worse than copying the current image, and the user is told so
    worse = "higher) and mean image" in printed
    assert worse and "worse than copying the current image" in captured.err
    # 12 s in 3 s chunks: one held out, so no test set, and the figures say they are from the selection set
    assert "selection and 0 test samples" in printed
    assert "samples, figures on the selection set: no independent test chunks): loss" in printed
    loaded = load_model(out, expect=HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), image_size=64))
    assert loaded.metadata.horizon == 5 and loaded.metadata.datasets[0].frames == 360
    assert loaded.metadata.datasets[0].scene == "rod" and loaded.metadata.reverse == (False,)
    assert loaded.metadata.training.config["lr_decay"] == 0.5 and loaded.metadata.training.config["epochs"] == 2
    assert loaded.metadata.metrics.held_out_set == "selection"
    assert (report / "predictions.png").exists() and (report / "metrics.json").exists()
    metrics = json.loads((report / "metrics.json").read_text())
    assert metrics["held_out"]["held_out_set"] == "selection"
    assert metrics["held_out_note"] == "figures on the selection set: no independent test chunks"
    assert (tmp_path / "rod_T5.pt.ckpt").exists()

    assert main(["model", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "T = 5 frames" in text and "tau_max = [0.2] Nm, reverse = [false]" in text
    assert "samples (figures on the selection set: no independent test chunks): loss" in text
    assert f"weights     sha256 {weights_sha256(out)[:12]} " in text
    assert main(["model", "info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["horizon"] == 5


def test_resume_with_more_epochs_continues_the_run(recording, tmp_path, capsys):
    out = tmp_path / "rod.pt"
    command = ["train", str(recording), "--horizon", "5", "--out", str(out), "--batch-size", "16", "--threads",
               "1", "--validation-chunk-s", "3", "--quiet"]
    assert main(command + ["--epochs", "1"]) == 0
    assert "trained 1 epoch in" in capsys.readouterr().out
    assert main(command + ["--epochs", "2", "--resume"]) == 0
    assert "trained 2 epochs (1 from the checkpoint) in" in capsys.readouterr().out
    training = load_model(out).metadata.training
    assert training.epochs == 2 and training.config["epochs"] == 2
    # settings that shape the result still tie the checkpoint to its run
    assert main(command + ["--epochs", "3", "--resume", "--seed", "4"]) == 2
    assert "belongs to another training run" in capsys.readouterr().err


def _train_one_epoch(recording, out):
    return main(["train", str(recording), "--horizon", "5", "--out", str(out), "--epochs", "1", "--batch-size",
                 "16", "--threads", "1", "--validation-chunk-s", "3", "--quiet"])


def test_a_recording_of_one_default_chunk_trains_on_shorter_chunks_and_says_so(recording, tmp_path, capsys):
    # 12 s is not longer than the default 20 s chunk: a first try must not need to know the setting. 0.9 s
    # chunks: 14, 2 held out (15 % of the samples), one selection, one test
    out = tmp_path / "rod.pt"
    assert main(["train", str(recording), "--horizon", "5", "--out", str(out), "--epochs", "1", "--batch-size",
                 "16", "--threads", "1", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert ("12.0 s of recording are too few chunks of 20 s (train.validation_chunk_s) to hold out about 15% in a "
            "selection and a test set: holding out chunks of 0.9 s instead") in captured.err
    assert "246 training, 22 selection and 22 test samples" in captured.out
    assert load_model(out).metadata.training.config["validation_chunk_s"] == 0.9  # what was used, recorded
    # asked for on the command line, the length is kept, and the refusal says what to pass
    assert main(["train", str(recording), "--horizon", "5", "--out", str(tmp_path / "other.pt"),
                 "--validation-chunk-s", "20", "--quiet"]) == 2
    assert "pass --validation-chunk-s 0.9" in capsys.readouterr().err


def test_train_creates_the_directory_of_its_output(recording, tmp_path):
    out = tmp_path / "models" / "new" / "rod.pt"
    assert _train_one_epoch(recording, out) == 0
    assert out.exists() and (out.parent / "rod.pt.ckpt").exists()


def test_an_unwritable_output_is_refused_before_training_without_a_traceback(recording, tmp_path, capsys):
    (tmp_path / "file.txt").write_text("a file, so nobody (root neither) can make a directory of it")
    out = tmp_path / "file.txt" / "rod.pt"
    assert _train_one_epoch(recording, out) == 2
    captured = capsys.readouterr()
    assert f"dnctl: error: cannot write the model (--out) {out}: {tmp_path / 'file.txt'}: not a directory" \
        in captured.err and "Traceback" not in captured.err
    assert "frames from" not in captured.out  # refused before the data were even prepared
    # a directory that exists but takes no file: said so, not /proc's "No such file or directory"
    assert _train_one_epoch(recording, Path("/proc/rod.pt")) == 2
    assert "cannot write the model (--out) /proc/rod.pt: /proc: a file cannot be created there (" \
        in capsys.readouterr().err


def test_a_model_that_cannot_be_written_after_training_is_a_clear_error(recording, tmp_path, capsys,
                                                                         monkeypatch):
    import model.export

    def full_disk(*args, **kwargs):  # what torch.jit.save raises when it cannot write
        raise RuntimeError("[enforce fail at inline_container.cc:747] . open file failed")
    monkeypatch.setattr(model.export, "export_model", full_disk)
    out = tmp_path / "rod.pt"
    assert _train_one_epoch(recording, out) == 2
    err = capsys.readouterr().err
    assert f"cannot write the model {out}: [enforce fail" in err and "Traceback" not in err
    assert f"add --resume --checkpoint {out}.ckpt and another --out" in err


def test_model_info_of_a_non_model_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    assert main(["model", "info", str(bad)]) == 2
    assert "not a TorchScript model" in capsys.readouterr().err


def test_train_refuses_a_missing_dataset(tmp_path, capsys):
    assert main(["train", str(tmp_path / "nothing"), "--horizon", "5", "--out", str(tmp_path / "m.pt")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_outputs_that_would_overwrite_a_recording_or_each_other_are_refused(recording, tmp_path, capsys):
    before = (recording / "frames.log").stat().st_size
    assert _train_one_epoch(recording, recording / "frames.log") == 2
    assert "--out " in capsys.readouterr().err and (recording / "frames.log").stat().st_size == before
    assert main(["train", str(recording), "-T", "5", "--out", str(tmp_path / "m.pt"), "--report",
                 str(recording / "report")]) == 2
    assert "--report" in capsys.readouterr().err and not (recording / "report").exists()
    assert main(["train", str(recording), "-T", "5", "--out", str(tmp_path / "m.pt"), "--checkpoint",
                 str(tmp_path / "m.pt")]) == 2
    assert "--out and --checkpoint are the same file" in capsys.readouterr().err
    assert len(open_dataset(recording)) == 360


def test_an_output_path_holding_something_else_is_refused_before_training(recording, tmp_path, capsys):
    # as root `--out /dev/null` replaced the device node with a file; a pipe shows the same without root
    pipe, notes = tmp_path / "pipe", tmp_path / "metrics.json"
    os.mkfifo(pipe)
    notes.write_text("{}")
    assert _train_one_epoch(recording, pipe) == 2
    err = capsys.readouterr().err
    assert f"--out: {pipe} exists and is not a regular file (a device, socket, pipe or broken link)" in err
    assert _train_one_epoch(recording, notes) == 2
    assert f"--out: {notes} exists and is not a dnctl model" in capsys.readouterr().err
    assert main(["train", str(recording), "-T", "5", "--out", str(tmp_path / "m.pt"), "--checkpoint",
                 str(notes)]) == 2
    assert f"the checkpoint: {notes} exists and is not a dnctl checkpoint" in capsys.readouterr().err
    assert pipe.is_fifo() and notes.read_text() == "{}" and not (tmp_path / "m.pt").exists()


def test_resuming_from_a_damaged_checkpoint_says_it_is_damaged(recording, tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert _train_one_epoch(recording, out) == 0
    checkpoint = tmp_path / "m.pt.ckpt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:2000])  # cut short, as by a full disk or a bad copy
    capsys.readouterr()
    assert main(["train", str(recording), "--horizon", "5", "--out", str(out), "--epochs", "2", "--batch-size",
                 "16", "--threads", "1", "--validation-chunk-s", "3", "--quiet", "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"the checkpoint {checkpoint} cannot be read (" in err and "a damaged or truncated file" in err
    assert "Traceback" not in err


def test_the_same_recording_twice_is_refused(recording, tmp_path, capsys):
    # its frames would be trained on and held out at once: the held-out figures would lie
    assert main(["train", str(recording), str(recording), "-T", "5", "--out", str(tmp_path / "m.pt"),
                 "--validation-chunk-s", "3"]) == 2
    assert "are the same recording" in capsys.readouterr().err


def test_a_copy_of_the_first_frames_of_a_recording_beside_it_is_refused(recording, tmp_path, capsys):
    import shutil
    trunc = tmp_path / "trunc"
    shutil.copytree(recording, trunc)
    (trunc / "closed.json").unlink()
    record_bytes = open_dataset(recording).layout.record_bytes
    with open(trunc / "frames.log", "r+b") as log:
        log.truncate(200 * record_bytes)
    assert len(open_dataset(trunc)) == 200
    assert main(["train", str(recording), str(trunc), "-T", "5", "--out", str(tmp_path / "m.pt"), "--epochs", "1",
                 "--batch-size", "16", "--threads", "1", "--quiet"]) == 2
    assert (f"{trunc} and {recording} overlap: 200 of the 200 frames of {trunc} (frame_index 0 .. 199) are also "
            f"in {recording}") in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()


def test_a_recording_with_a_nan_is_refused_naming_the_field_and_frame(recording):
    from model.config import TrainConfig
    from model.train import TrainingData, TrainingError
    dataset = open_dataset(recording)
    position = np.array(dataset.position)
    position[100:103, 0] = np.nan
    dataset.position = position
    with pytest.raises(TrainingError, match=r"position is not finite \(NaN or inf\) in 3 frame\(s\), the first at "
                                            r"frame_index 100"):
        TrainingData([dataset], TrainConfig(horizon=5, validation_chunk_s=3.0), paths=[str(recording)])


def test_a_run_with_no_finite_validation_loss_exports_nothing(recording, tmp_path, capsys, monkeypatch):
    import model.train
    monkeypatch.setattr(model.train, "validation_loss", lambda *args: float("nan"))
    out = tmp_path / "m.pt"
    assert _train_one_epoch(recording, out) == 2
    assert "no epoch reached a finite validation loss" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("bad", ["-1", "4294967296", "1e3"])
def test_a_seed_out_of_range_is_a_usage_error(recording, tmp_path, capsys, bad):
    with pytest.raises(SystemExit) as caught:
        main(["train", str(recording), "-T", "5", "--out", str(tmp_path / "m.pt"), "--seed", bad])
    assert caught.value.code == 2 and "a seed in 0..4294967295" in capsys.readouterr().err


def test_loading_a_checkpoint_instead_of_the_model_says_so(recording, tmp_path):
    from model.loading import ModelLoadError
    out = tmp_path / "rod.pt"
    assert _train_one_epoch(recording, out) == 0
    with pytest.raises(ModelLoadError, match=r"is a training checkpoint \(torch.save\), not an exported model"):
        load_model(f"{out}.ckpt")


def test_metrics_json_is_strict_json_even_with_a_nan():
    import math

    from model.jsonable import as_json
    assert json.loads(json.dumps(as_json({"a": [1.0, math.nan], "b": {"c": math.inf}}), allow_nan=False)) == \
        {"a": [1.0, None], "b": {"c": None}}
    assert as_json({"image": b"\x00\xff", "t": (1, -math.inf)}) == \
        {"image": "AP8=", "t": [1, None]}  # as the tools print wire data: images as base64


def test_a_model_worse_than_copying_is_called_higher_not_negative_lower():
    from model.loading import chamfer_gain
    from tools.cmd_model import _lower
    assert (_lower(42.4), _lower(-2997.0)) == ("42 % lower", "2997 % higher")
    assert (chamfer_gain(3.0, 4.0), chamfer_gain(8.0, 4.0), chamfer_gain(1.0, 0.0)) == (0.25, -1.0, 0.0)


def test_training_on_a_recording_that_was_not_closed_says_so_first(recording, tmp_path, capsys):
    import shutil

    killed = tmp_path / "killed"
    shutil.copytree(recording, killed)
    (killed / "closed.json").unlink()  # as after kill -9 (or still being written)
    assert main(["train", str(killed), "--horizon", "5", "--out", str(tmp_path / "m.pt"), "--epochs", "1",
                 "--batch-size", "16", "--threads", "1", "--quiet"]) == 0
    assert f"note: {killed}: not closed cleanly (the recorder was killed)" in capsys.readouterr().err
    assert main(["train", str(recording), "--horizon", "5", "--out", str(tmp_path / "n.pt"), "--epochs", "1",
                 "--batch-size", "16", "--threads", "1", "--quiet"]) == 0
    assert "note: " + str(recording) not in capsys.readouterr().err  # an intact one is not mentioned


def test_a_damaged_close_record_or_background_does_not_stop_info_or_train(recording, tmp_path, capsys):
    # every record in frames.log is whole: closed.json (garbage) and background.npy (cut short) are side files
    import shutil
    damaged = tmp_path / "damaged"
    shutil.copytree(recording, damaged)
    (damaged / "closed.json").write_text("garbage")
    background = damaged / "background.npy"
    np.save(background, np.full((64, 64), 30, np.uint8))
    background.write_bytes(background.read_bytes()[:1000])  # cut short, as by a full disk or a bad copy
    assert main(["dataset", "info", str(damaged)]) == 0
    text = capsys.readouterr().out
    assert "frames        360" in text and "not closed cleanly (its closed.json cannot be read)" in text
    assert f"{damaged / 'closed.json'}: cannot read the close record" in text
    assert f"{damaged / 'background.npy'}: cannot read the background" in text and "intact" not in text
    assert main(["train", str(damaged), "--horizon", "5", "--out", str(tmp_path / "m.pt"), "--epochs", "1",
                 "--batch-size", "16", "--threads", "1", "--validation-chunk-s", "3", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "training on its 360 frames" in captured.err and "cannot read the background" in captured.err
    assert (tmp_path / "m.pt").exists()
