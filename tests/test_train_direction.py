"""A rod model trained here, on a short lockstep recording (2,400 frames, 6 epochs), predicts the rod turning
the right way: on held-out states, +tau_max turns the predicted rod counter-clockwise (the sim's positive
joint direction) and -tau_max clockwise, the rod's angle measured in the predicted image; and from fresh
states of the simulator the predicted turn matches the one the simulator makes under the same torques."""
import numpy as np
import pytest
import torch

from bench.sim_recording import record_sim
from model.config import TrainConfig
from model.dataset import open_dataset
from model.metrics import pick_samples
from model.report import sweep_predictions
from model.train import TrainingData, train

torch.set_num_threads(1)

HORIZON = 10


def rod_angle(image: np.ndarray, pivot: tuple[float, float]) -> float:
    """Angle in rad of the rod in an (S, S) image in [0, 1] (intensity-weighted centroid about the pivot):
    0 hanging down, positive towards the right of the image bottom (counter-clockwise on screen)."""
    ys, xs = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    weight = image.sum()
    cx, cy = (image * xs).sum() / weight, (image * ys).sum() / weight
    return float(np.arctan2(cx - pivot[0], cy - pivot[1]))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    path = tmp_path_factory.mktemp("rod") / "rec"
    record_sim(path, "rod", 2400, seed=7, progress=False)
    config = TrainConfig(horizon=HORIZON, epochs=6, batch_size=32, threads=1, validation_chunk_s=10.0)
    return train(TrainingData([open_dataset(path)], config), config, progress=False)


def test_angle_measure_follows_the_joint(trained):
    data = trained.data
    frequency = data.binary[data.train_index].mean(axis=0)
    ys, xs = np.nonzero(frequency >= 0.95 * frequency.max())  # the rod's root is always in the picture
    pivot = (xs.mean(), ys.mean())
    angles = np.array([rod_angle(data.binary[t].astype(np.float32), pivot) for t in data.train_index[::10]])
    position = data.joint[data.train_index[::10], 0, 0]
    assert np.corrcoef(angles, position)[0, 1] > 0.95
    assert np.polyfit(position, angles, 1)[0] > 0  # positive joint angle = positive image angle


def test_plus_and_minus_tau_max_turn_the_predicted_rod_opposite_correct_ways(trained):
    data = trained.data
    frequency = data.binary[data.train_index].mean(axis=0)
    ys, xs = np.nonzero(frequency >= 0.95 * frequency.max())
    pivot = (xs.mean(), ys.mean())
    states = pick_samples(data.validation_index, 40)
    sweep = sweep_predictions(trained.net, data, states)  # (B, 3, S, S): -tau_max, 0, +tau_max
    minus = np.array([rod_angle(p[0], pivot) for p in sweep])
    zero = np.array([rod_angle(p[1], pivot) for p in sweep])
    plus = np.array([rod_angle(p[2], pivot) for p in sweep])
    difference = plus - minus
    assert np.mean(difference > 0) >= 0.9, f"+tau_max not counter-clockwise of -tau_max: {difference}"
    assert np.median(difference) > np.radians(10)
    # zero torque lies between the two for most states
    assert np.mean((minus < zero) & (zero < plus)) >= 0.75


def test_predicted_turn_matches_what_the_simulator_does_from_fresh_states(trained):
    from bench.sim_recording import torque_probes

    data = trained.data
    frequency = data.binary[data.train_index].mean(axis=0)
    ys, xs = np.nonzero(frequency >= 0.95 * frequency.max())
    pivot = (xs.mean(), ys.mean())
    probes = torque_probes("rod", seed=21, frames=[150, 300, 450], horizon=HORIZON, fractions=(-1.0, 1.0))
    for probe in probes:
        with torch.no_grad():
            predicted = trained.net(torch.from_numpy(probe.image).expand(2, -1, -1, -1),
                                    torch.from_numpy(probe.joint).float().expand(2, -1, -1),
                                    torch.from_numpy(probe.sequences).float()).numpy()
        simulated_turn = rod_angle(probe.outcomes[1].astype(np.float32), pivot) - rod_angle(
            probe.outcomes[0].astype(np.float32), pivot)
        predicted_turn = rod_angle(predicted[1], pivot) - rod_angle(predicted[0], pivot)
        assert simulated_turn > np.radians(5), "the sim's rod should turn counter-clockwise under +tau_max"
        assert predicted_turn > 0.3 * simulated_turn, (probe.frame, predicted_turn, simulated_turn)
