"""Training mechanics on a tiny synthetic pendulum (no simulator): the split by time, no sample across a gap,
seeded and resumable training, metrics and baselines, the command line."""
import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from model.metrics import held_out_figures, mean_image_mask
from model.config import PerceptionConfig, TrainConfig
from model.recording_metadata import RecordingMetadata
from model.train import TrainingData, TrainingError, train, validation_loss

torch.set_num_threads(1)

S = 64
TAU_MAX = 0.2


class ArrayDataset:
    """The access pattern of model.dataset.Dataset over in-memory arrays."""

    def __init__(self, arrays: dict, metadata: dict, segments: list, path: str = "synthetic"):
        for name, value in arrays.items():
            setattr(self, name, value)
        self.metadata = RecordingMetadata.from_json(metadata)
        self._segments = segments
        self.path = path

    def segments(self):
        return list(self._segments)


def pendulum_dataset(frames: int, seed: int = 0, gap_at: int | None = None) -> ArrayDataset:
    """A weighted rod under random torque at 30 Hz, drawn as a 64x64 binary image with its flow.

    Frame ``gap_at`` (if given) starts a new segment, as after dropped frames.
    """
    rng = np.random.default_rng(seed)
    dt, theta, omega, tau = 1 / 30, 0.0, 0.0, 0.0
    pivot, length = np.array([32.0, 12.0]), 30.0
    arrays = {k: [] for k in ("binary", "flow", "position", "velocity", "joint_torque", "command", "timestamp")}
    for frame in range(frames):
        tip = pivot + length * np.array([np.sin(theta), np.cos(theta)])
        image = np.zeros((S, S), np.uint8)
        cv2.line(image, tuple(int(v) for v in pivot), tuple(int(round(v)) for v in tip), 1, 3)
        flow = np.zeros((2, S, S), np.float32)
        ys, xs = np.nonzero(image)
        radius = np.hypot(xs - pivot[0], ys - pivot[1])
        flow[0, ys, xs] = np.clip(radius * omega * np.cos(theta) * dt / 4, -1, 1)
        flow[1, ys, xs] = np.clip(-radius * omega * np.sin(theta) * dt / 4, -1, 1)
        arrays["binary"].append(image)
        arrays["flow"].append(flow)
        arrays["position"].append([theta])
        arrays["velocity"].append([omega])
        arrays["joint_torque"].append([tau])
        tau = float(np.clip(tau + rng.uniform(-0.1, 0.1), -TAU_MAX, TAU_MAX))
        arrays["command"].append([tau])
        arrays["timestamp"].append(frame * dt)
        for _ in range(10):
            omega += (-9.0 * np.sin(theta) - 0.8 * omega + 60.0 * tau) * dt / 10
            theta += omega * dt / 10
    arrays = {k: np.asarray(v, np.float32 if k != "binary" else np.uint8) for k, v in arrays.items()}
    arrays["timestamp"] = arrays["timestamp"].astype(np.float64)
    arrays["depth"] = None
    segments = [(0, frames)] if gap_at is None else [(0, gap_at), (gap_at, frames)]
    return ArrayDataset(arrays, {"tau_max": [TAU_MAX], "rate_hz": 30.0, "scene": "pendulum"}, segments)


@pytest.fixture(scope="module")
def data():
    return TrainingData([pendulum_dataset(900, gap_at=450)], CONFIG)


def _windows(frames, horizon):
    return {int(t) + k for t in frames for k in range(horizon + 1)}


def test_validation_is_held_out_by_time_and_no_sample_crosses_a_gap(data):
    held_out = np.concatenate([data.validation_index, data.test_index])
    assert not _windows(data.train_index, data.horizon) & _windows(held_out, data.horizon)
    assert 0.15 < len(held_out) / (len(data.train_index) + len(held_out)) < 0.35
    for t in np.concatenate([data.train_index, held_out]):
        assert not (t < 450 < t + data.horizon + 1), f"sample {t} spans the gap at 450"
    assert 450 not in held_out and 450 not in data.train_index and 451 in np.concatenate([data.train_index, held_out])
    # held-out chunks are spread over the recording, not only its end
    assert held_out.min() < 450 < held_out.max()


def _chunk_of(frames, chunk=150):  # the fixture's runs (0, 450), (450, 900) cut into 5 s = 150 frame chunks
    return {int(t) // chunk for t in frames}


def test_held_out_chunks_split_into_a_selection_and_a_test_set(data):
    # 6 chunks, 2 held out (numbers 1 and 4): the first selects the epoch, the second is the test set
    assert _chunk_of(data.validation_index) == {1} and _chunk_of(data.test_index) == {4}
    assert not _windows(data.validation_index, data.horizon) & _windows(data.test_index, data.horizon)
    # every sample but frame 450, the first after the gap (its flow would span the gap)
    every_sample = [t for start in range(0, 900, 150)
                    for t in range(start + (start == 450), start + 150 - data.horizon)]
    assert sorted(np.concatenate([data.train_index, data.validation_index, data.test_index])) == every_sample
    assert data.figures_set == "test" and data.figures_index is data.test_index


def test_too_few_held_out_chunks_give_figures_on_the_selection_set_that_say_so():
    short = dataclasses.replace(CONFIG, validation_chunk_s=2.0, validation_fraction=0.15)
    few = TrainingData([pendulum_dataset(300)], short)  # 5 chunks, 1 held out
    assert len(few.test_index) == 0 and np.array_equal(few.validation_index, np.arange(120, 175))  # chunk 2
    assert few.figures_set == "selection" and few.figures_index is few.validation_index
    result = train(few, dataclasses.replace(short, epochs=1, batch_size=16), progress=False)
    assert result.figures.held_out_set == "selection" and result.metadata.metrics.held_out_set == "selection"
    assert np.array_equal(result.figures.frames, few.validation_index)


def test_batches_use_the_applied_command_and_the_future_image(data):
    t = data.train_index[:4]
    batch = data.batch(t)
    assert batch.image.shape == (4, 3, S, S) and batch.torques.shape == (4, data.horizon, 1)
    assert torch.equal(batch.torques[:, :, 0], torch.from_numpy(data.command[t[:, None] + np.arange(5), 0]))
    assert torch.equal(batch.future, torch.from_numpy(data.binary[t + 5].astype(np.float32)))
    assert float(batch.target.max()) == pytest.approx(1.0)


def test_normalisation_comes_from_the_data(data):
    normalisation = data.normalisation()
    assert normalisation.torque_scale == (TAU_MAX,)
    assert normalisation.image_mean[0] == pytest.approx(float(data.binary[data.train_index].mean()), rel=1e-5)
    assert normalisation.joint_std[0][1] > 0.1  # the rod does swing


def test_too_little_data_is_refused():
    with pytest.raises(TrainingError, match="too little data"):
        TrainingData([pendulum_dataset(12)], TrainConfig(horizon=10))


def test_a_recording_of_one_validation_chunk_is_refused_saying_why_and_what_to_do():
    # 10 s at 30 Hz is one 20 s chunk: nothing can be held out
    with pytest.raises(TrainingError, match=r"0 validation samples from 300 frames: the recording \(10.0 s\) is "
                                            r"not longer than one validation chunk \(20 s\).*record longer or "
                                            r"pass --validation-chunk-s 0.8 "):
        TrainingData([pendulum_dataset(300)], TrainConfig(horizon=5))
    data = TrainingData([pendulum_dataset(300)], TrainConfig(horizon=5, validation_chunk_s=0.8))  # the advice works
    assert len(data.validation_index) > 0 and len(data.test_index) > 0


def light_dataset(frames: int) -> ArrayDataset:
    """``frames`` frames at 30 Hz of 8 x 8 images and random joint values: enough for the split, cheap at
    10,800 frames."""
    rng = np.random.default_rng(frames)
    binary = np.zeros((frames, 8, 8), np.uint8)
    binary[:, 2:5, 3:5] = 1
    arrays = {"binary": binary, "flow": np.zeros((frames, 2, 8, 8), np.float16), "depth": None,
              "timestamp": np.arange(frames) / 30.0, "frame_index": np.arange(frames)}
    arrays.update({name: rng.normal(size=(frames, 1)) for name in ("position", "velocity", "joint_torque",
                                                                     "command")})
    return ArrayDataset(arrays, {"tau_max": [TAU_MAX], "rate_hz": 30.0, "scene": "pendulum"}, [(0, frames)])


@pytest.mark.parametrize("frames", [570, 1170, 1350, 1800, 4800, 10800])
def test_dnctl_train_holds_out_about_the_fraction_with_a_test_set_at_any_length(frames):
    # 19, 39, 45, 60, 160 s, 6 minutes: with 20 s chunks 39 s held out 49 % and no test set, 160 s 12.5 %
    data = TrainingData([light_dataset(frames)], TrainConfig(horizon=10), shorten_chunks=True)
    held = len(data.validation_index) + len(data.test_index)
    assert abs(held / (held + len(data.train_index)) - 0.15) <= 0.0225  # 12.75 .. 17.25 % (SPLIT_TOLERANCE)
    assert len(data.test_index) > 0 and data.figures_set == "test"
    windows = [_windows(part, 10) for part in (data.train_index, data.validation_index, data.test_index)]
    assert not (windows[0] & windows[1] or windows[0] & windows[2] or windows[1] & windows[2])
    if frames == 10800:  # the documented demo: split as ever, 18 chunks of 20 s, 3, 9 and 15 held out
        assert data.config.validation_chunk_s == 20.0
        assert np.array_equal(data.validation_index, np.r_[1800:2390, 9000:9590])
        assert np.array_equal(data.test_index, np.arange(5400, 5990))
    else:
        assert data.config.validation_chunk_s < 20.0


CONFIG = TrainConfig(horizon=5, epochs=4, batch_size=32, patience=10, threads=1, validation_chunk_s=5.0,
                     validation_fraction=0.25)


def test_training_lowers_the_loss_is_seeded_and_resumes_exactly(data, tmp_path):
    first = train(data, CONFIG, checkpoint=tmp_path / "a.ckpt", progress=False)
    assert first.history[-1].train_loss < first.history[0].train_loss
    # the kept epoch is the one best on the selection set; the figures are on the test set
    kept = first.history[first.best_epoch].validation_loss
    assert validation_loss(first.net, data, data.validation_index) == pytest.approx(kept, rel=1e-5)
    assert kept == min(r.validation_loss for r in first.history)
    assert np.array_equal(first.figures.frames, data.test_index)
    assert first.metadata.metrics.samples == len(data.test_index) and first.metadata.metrics.held_out_set == "test"
    assert first.metadata.training.epochs == 4 and first.metadata.horizon == 5
    # interrupted (Ctrl-C) after two epochs, then resumed: the same weights as the uninterrupted run
    def interrupt(record):
        if record.epoch == 1:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        train(data, CONFIG, checkpoint=tmp_path / "b.ckpt", progress=False, on_epoch=interrupt)
    resumed = train(data, CONFIG, checkpoint=tmp_path / "b.ckpt", resume=True, progress=False)
    assert [r.epoch for r in resumed.history] == [0, 1, 2, 3]
    for a, b in zip(first.net.state_dict().values(), resumed.net.state_dict().values()):
        assert torch.equal(a, b)


def test_resume_refuses_a_checkpoint_of_another_run(data, tmp_path):
    train(data, dataclasses.replace(CONFIG, epochs=1), checkpoint=tmp_path / "c.ckpt", progress=False)
    with pytest.raises(TrainingError, match=r"another training run \(seed 0 then, 5 now\); delete it"):
        train(data, dataclasses.replace(CONFIG, epochs=1, seed=5), checkpoint=tmp_path / "c.ckpt",
              resume=True, progress=False)


@pytest.mark.parametrize("damage", ["truncated", "junk"])
def test_resume_from_a_damaged_checkpoint_is_a_training_error_naming_it(data, tmp_path, damage):
    checkpoint = tmp_path / "c.ckpt"
    train(data, dataclasses.replace(CONFIG, epochs=1), checkpoint=checkpoint, progress=False)
    raw = checkpoint.read_bytes()
    checkpoint.write_bytes(raw[:len(raw) // 2] if damage == "truncated" else b"\x80\x04junk" * 100)
    with pytest.raises(TrainingError, match=rf"the checkpoint {checkpoint} cannot be read \(.+\): a damaged or "
                                            r"truncated file; delete it"):
        train(data, dataclasses.replace(CONFIG, epochs=1), checkpoint=checkpoint, resume=True, progress=False)


def test_training_refuses_a_config_other_than_the_one_its_data_was_prepared_with(data):
    assert data.config == CONFIG and data.horizon == 5
    with pytest.raises(TrainingError, match=r"prepared with other settings than the config's: horizon 5 \(config: "
                                            r"10\), beta 0.5 \(config: 0.7\)"):
        train(data, dataclasses.replace(CONFIG, horizon=10, beta=0.7), progress=False)


def test_a_run_stopped_by_its_time_budget_resumes_with_more_time(data, tmp_path):
    cut = train(data, dataclasses.replace(CONFIG, epochs=3, max_minutes=1e-4), checkpoint=tmp_path / "d.ckpt",
                progress=False)
    assert cut.stopped_because == "time budget" and len(cut.history) == 1
    resumed = train(data, dataclasses.replace(CONFIG, epochs=3, max_minutes=60), checkpoint=tmp_path / "d.ckpt",
                    resume=True, progress=False)
    assert resumed.resumed_epochs == 1 and resumed.stopped_because == "epochs"
    assert [r.epoch for r in resumed.history] == [0, 1, 2] and resumed.history[0] == cut.history[0]


def test_a_checkpoint_that_cannot_be_written_is_a_training_error(data, tmp_path):
    (tmp_path / "file.txt").write_text("not a directory")
    with pytest.raises(TrainingError, match="cannot write the checkpoint .*file.txt/c.ckpt"):
        train(data, dataclasses.replace(CONFIG, epochs=1), checkpoint=tmp_path / "file.txt" / "c.ckpt",
              progress=False)


def test_metrics_and_baselines(data):
    net = train(data, dataclasses.replace(CONFIG, epochs=1), progress=False).net
    figures = held_out_figures(net, data, data.test_index, held_out_set="test")
    assert figures.chamfer.shape == figures.copy.shape == (len(data.test_index),)
    assert (figures.copy >= 0).all() and figures.copy.mean() > 0
    mask = mean_image_mask(data)
    area = data.binary[data.train_index].sum(axis=(1, 2)).mean()
    assert abs(int(mask.sum()) - area) <= 0.2 * area
    summary = figures.summary()
    assert summary.samples == len(data.test_index) and summary.held_out_set == "test"
    assert summary.copy_mean == pytest.approx(float(figures.copy.mean()))
    assert summary.gain_over_copy == pytest.approx(1 - figures.chamfer.mean() / figures.copy.mean())
    assert json.loads(json.dumps(dataclasses.asdict(summary)))["samples"] == len(data.test_index)


def test_report_directory(data, tmp_path):
    from model.report import write_report

    result = train(data, dataclasses.replace(CONFIG, epochs=1), progress=False)
    files = write_report(result, tmp_path / "report", samples=3)
    names = {f.name for f in files}
    assert names == {"predictions.png", "torque_sweep.png", "learning_curve.png", "chamfer.png", "metrics.json"}
    for f in files:
        if f.suffix == ".png":
            assert f.read_bytes().startswith(b"\x89PNG")
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["held_out"]["samples"] == len(data.test_index) and metrics["held_out"]["held_out_set"] == "test"
    assert metrics["held_out_note"] == "test set"
    assert metrics["metadata"]["horizon"] == 5 and 0.2 <= metrics["threshold"] <= 0.8


def test_two_recordings_with_depth_and_two_actuators():
    def two_actuator_depth(seed):
        base = pendulum_dataset(300, seed=seed)
        arrays = {name: getattr(base, name) for name in ("binary", "flow", "timestamp")}
        for name in ("position", "velocity", "joint_torque", "command"):
            values = getattr(base, name)
            arrays[name] = np.concatenate([values, -values], axis=1)
        arrays["depth"] = (base.binary * 0.5).astype(np.float16)
        return ArrayDataset(arrays, {"tau_max": [TAU_MAX, 0.3], "rate_hz": 30.0, "source": "cloth"}, [(0, 300)])

    short = dataclasses.replace(CONFIG, validation_chunk_s=2.0, validation_fraction=0.15)
    data = TrainingData([two_actuator_depth(1), two_actuator_depth(2)], short)
    assert data.spec.channels == 4 and data.spec.num_actuators == 2
    assert data.facts.tau_max == (TAU_MAX, 0.3) and data.facts.scene == "cloth"
    samples = np.concatenate([data.train_index, data.validation_index])
    assert not np.any((samples < 300) & (samples + 5 >= 300)), "a sample spans the two recordings"
    assert len(data.normalisation().image_mean) == 4
    result = train(data, dataclasses.replace(short, epochs=1), progress=False)
    assert result.metadata.channels == 4 and result.metadata.use_depth and result.metadata.tau_max == (TAU_MAX, 0.3)


def _part(dataset: ArrayDataset, start: int, stop: int, path: str) -> ArrayDataset:
    names = ("binary", "flow", "timestamp", "position", "velocity", "joint_torque", "command")
    arrays = {name: getattr(dataset, name)[start:stop] for name in names}
    arrays.update(depth=None, frame_index=np.arange(start, stop))
    return ArrayDataset(arrays, {"tau_max": [TAU_MAX], "rate_hz": 30.0, "scene": "pendulum"},
                        [(0, stop - start)], path=path)


def test_a_recording_that_overlaps_another_is_refused_naming_both():
    # a copy of the first 100 frames (a recording cut short) or of the middle, beside the whole: its frames
    # would be trained on and held out at once, as with a whole copy
    whole = pendulum_dataset(300)
    whole.path = "rec"
    for start, stop in ((0, 100), (120, 280)):
        part = _part(whole, start, stop, "trunc")
        for datasets, first in (([whole, part], "trunc"), ([part, whole], "rec")):
            with pytest.raises(TrainingError, match=rf"{first} and {'rec' if first == 'trunc' else 'trunc'} "
                                                    rf"overlap: {stop - start} of the"):
                TrainingData(datasets, TrainConfig(horizon=5))
    with pytest.raises(TrainingError, match=r"trunc and rec overlap: 100 of the 100 frames of trunc \(frame_index "
                                            r"0 \.\. 99\) are also in rec: .*give each frame once"):
        TrainingData([whole, _part(whole, 0, 100, "trunc")], TrainConfig(horizon=5))
    # T frames in common make no sample in both; another recording of the rod trains beside it
    TrainingData([whole, _part(whole, 0, 5, "few")], TrainConfig(horizon=5, validation_chunk_s=2.0))
    TrainingData([whole, pendulum_dataset(300, seed=1)], TrainConfig(horizon=5, validation_chunk_s=2.0))


def test_recordings_that_disagree_are_refused():
    other = pendulum_dataset(300)
    other.metadata = RecordingMetadata(tau_max=(0.3,), rate_hz=30.0)
    with pytest.raises(TrainingError, match="tau_max"):
        TrainingData([pendulum_dataset(300), other], TrainConfig(horizon=5))


@pytest.mark.parametrize("change, field", [({"source": "string"}, "scene"),
                                           ({"perception": PerceptionConfig(threshold=60)}, "perception.threshold"),
                                           ({"rate_hz": 15.0}, "rate_hz")])
def test_recordings_of_another_scene_perception_or_rate_are_refused(change, field):
    # the model's metadata (scene, perception, rate) would otherwise be the first recording's alone
    first, other = pendulum_dataset(300), pendulum_dataset(300, seed=1)
    first.path, other.path = "rec-a", "rec-b"
    other.metadata = dataclasses.replace(other.metadata, **change)
    with pytest.raises(TrainingError, match="^rec-b: ") as refused:
        TrainingData([first, other], TrainConfig(horizon=5))
    assert field in str(refused.value) and "rec-a" in str(refused.value)
    TrainingData([first, pendulum_dataset(300, seed=1)], TrainConfig(horizon=5))  # the same settings train together


def test_the_motors_direction_goes_from_the_recordings_into_the_model_and_must_agree():
    # a model holds in the direction its recordings were made in; one said by either recording is kept
    forward, reversed_, unsaid = (pendulum_dataset(300, seed=k) for k in range(3))
    for dataset, name, reverse in ((forward, "rec-a", (False,)), (reversed_, "rec-b", (True,)), (unsaid, "rec-c", ())):
        dataset.path, dataset.metadata = name, dataclasses.replace(dataset.metadata, motors_reverse=reverse)
    with pytest.raises(TrainingError, match=r"^rec-b: its motors' directions \(motors_reverse \[True\]\) differ "
                                            r"from rec-a's \(\[False\]\)"):
        TrainingData([forward, reversed_], TrainConfig(horizon=5))
    assert TrainingData([unsaid, reversed_], TrainConfig(horizon=5)).facts.reverse == (True,)
    assert TrainingData([unsaid], TrainConfig(horizon=5, validation_chunk_s=2.0)).facts.reverse == ()
    wrong = pendulum_dataset(300)
    wrong.metadata = dataclasses.replace(wrong.metadata, motors_reverse=(True, False))
    with pytest.raises(TrainingError, match="2 motor directions"):
        TrainingData([wrong], TrainConfig(horizon=5))


def test_the_motors_zeros_go_from_the_recordings_into_the_model_and_differing_ones_are_warned_of():
    # re-zeroing the motors (Homing Offset) at another pose between two recordings shifts the positions of one
    first, rezeroed, unsaid = (pendulum_dataset(300, seed=k) for k in range(3))
    for dataset, name, zeros in ((first, "rec-a", (-3.1416,)), (rezeroed, "rec-b", (-1.5708,)), (unsaid, "rec-c", ())):
        dataset.path, dataset.metadata = name, dataclasses.replace(dataset.metadata, motors_zero_offset_rad=zeros)
    data = TrainingData([unsaid, first, rezeroed], TrainConfig(horizon=5))
    assert data.facts.zero_offset_rad == (-3.1416,)  # the first recording that says them
    (warning,) = data.warnings
    assert warning.startswith("rec-b: its motors' zeros (Homing Offset) [-1.571] rad differ from rec-a's "
                              "[-3.142] rad: if the motors were zeroed again at another pose")
    near, turned = pendulum_dataset(300, seed=4), pendulum_dataset(300, seed=5)
    near.path, near.metadata = "rec-d", dataclasses.replace(near.metadata, motors_zero_offset_rad=(-3.13,))
    turned.path, turned.metadata = "rec-e", dataclasses.replace(turned.metadata, motors_zero_offset_rad=(3.1416,))
    assert TrainingData([first, near, turned], TrainConfig(horizon=5)).warnings == ()  # 0.01 rad, a whole turn
    assert TrainingData([unsaid], TrainConfig(horizon=5, validation_chunk_s=2.0)).facts.zero_offset_rad == ()
    wrong = pendulum_dataset(300)
    wrong.metadata = dataclasses.replace(wrong.metadata, motors_zero_offset_rad=(0.0, 0.0))
    with pytest.raises(TrainingError, match="2 motor zeros"):
        TrainingData([wrong], TrainConfig(horizon=5))


def test_time_budget_cuts_the_running_epoch(data):
    result = train(data, dataclasses.replace(CONFIG, epochs=50, max_minutes=1e-4), progress=False)
    assert result.stopped_because == "time budget"
    assert len(result.history) == 1 and result.best_epoch == 0
