"""`dnctl eval`: the Rate(th) metric, target rendering, option checks and a tiny end-to-end evaluation."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from daemon.config import load_config
from model.loading import weights_sha256
from tools.cmd_eval import EvalOptions, evaluate
from tools.eval_scenes import TARGETS, EvalError, render_target, scene_config
from tools.eval_summary import SettingSummary, TargetSummary, checks
from tools.rate_metrics import rate, th10
from tools.cli import main

torch.set_num_threads(1)


def export_for(path, scene: str, horizon: int):
    """An untrained model (plumbing, not quality) whose metadata says it was trained on a ``scene`` recording."""
    from model.export import export_untrained
    from model.loading import DatasetIdentity
    return export_untrained(path, horizon=horizon,
                            datasets=(DatasetIdentity(f"/data/{scene}", "0" * 64, 100, scene=scene),))


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained exported rod models for T = 5."""
    directory = tmp_path_factory.mktemp("models")
    export_for(directory / "rod_T5.pt", "rod", 5)
    return directory


def test_rate_is_the_fraction_of_frames_below_the_threshold():
    chamfers = np.array([5.0, 1.0, 3.0, 3.0, 10.0])
    np.testing.assert_allclose(rate(chamfers, np.array([0.0, 1.0, 1.5, 3.0, 3.5, 11.0])),
                               [0.0, 0.0, 0.2, 0.2, 0.6, 1.0])
    assert th10(np.arange(101.0)) == pytest.approx(10.0)
    grid = np.linspace(0, 12, 50)
    assert np.all(np.diff(rate(chamfers, grid)) >= 0)


def test_the_shortfall_against_no_optimization_is_exact_between_grid_points():
    from tools.rate_metrics import largest_shortfall
    reference = np.array([10.5, 10.6, 10.7, 50.0, 60.0])      # No Optimization: 3 of 5 frames just above 10 px
    chamfers = np.array([11.0, 11.0, 11.0, 12.0, 12.0])       # the setting gets there a little later
    grid = np.linspace(0.0, 60.0, 7)                          # 0, 10, 20, ...: no point falls in the dip
    assert np.all(rate(chamfers, grid) >= rate(reference, grid))
    shortfall, at_px = largest_shortfall(chamfers, reference)
    assert shortfall == pytest.approx(0.6) and 10.7 < at_px <= 11.0
    assert largest_shortfall(reference - 1.0, reference) == (0.0, 0.0)  # everywhere at least as high
    assert largest_shortfall(reference, reference) == (0.0, 0.0)


def test_every_scene_has_two_targets_one_holdable_and_one_not_where_the_physics_allows():
    for scene, targets in TARGETS.items():
        assert len({t.name for t in targets}) == 2 and targets[0].holdable, scene
        assert targets[1].holdable == (scene == "cloth"), scene  # on the table every cloth shape rests


def test_rod_targets_render_through_perception_and_differ():
    config = scene_config(load_config(None, []), "rod", 1000)
    a1, a2 = (render_target(config, target) for target in TARGETS["rod"])
    assert a1.shape == (64, 64) and a1.dtype == np.uint8 and set(np.unique(a1)) == {0, 1}
    assert 20 < a1.sum() < 600 and 20 < a2.sum() < 600
    assert np.logical_xor(a1, a2).sum() > 0.5 * a1.sum()
    # A2 is raised higher than A1: its pixels reach further sideways (the rod turns counter-clockwise)
    assert abs(np.nonzero(a2)[1].mean() - 32) > abs(np.nonzero(a1)[1].mean() - 32) + 1


@pytest.mark.parametrize("scene, index, pose, threshold", [
    ("rod", 0, "angle=0.30", None), ("rod", 0, "angle=0.30", 130), ("string", 1, "arm=0,tilt=0.3", 105)])
def test_sim_target_and_the_eval_target_of_the_same_pose_are_the_same_image(tmp_path, scene, index, pose,
                                                                            threshold):
    """One target renderer (tools.cmd_sim.target_mask), whatever perception the models bring."""
    import cv2
    target = TARGETS[scene][index]
    overrides = [] if threshold is None else [f"perception.threshold={threshold}"]
    out = tmp_path / "t.png"
    arguments = ["sim", "target", "--scene", scene, "--seed", "1000", "--pose", pose, "--out", str(out)]
    assert main(arguments + [part for o in overrides for part in ("--set", o)]) == 0
    written = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE) // 255
    evaluated = render_target(scene_config(load_config(None, overrides), scene, 1000), target)
    assert written.sum() > 20
    np.testing.assert_array_equal(written, evaluated)


@pytest.mark.parametrize("options, message", [
    (dict(scenes=("moon",)), "unknown scene"),
    (dict(methods=("newton",)), "unknown method"),
    (dict(methods=("none",)), "unknown method"),
    (dict(horizons=(0,)), "horizons"),
    (dict(episodes=0), "episodes"),
])
def test_bad_options_are_refused(options, message):
    with pytest.raises(EvalError, match=message):
        EvalOptions(models="models", **options)


@pytest.mark.parametrize("seconds", [0.01, 1 / 60])
def test_an_episode_shorter_than_one_control_cycle_is_refused(models, tmp_path, seconds):
    """round(seconds * 30 Hz) = 0 cycles: no frame to score (it crashed in the episode trace)."""
    options = EvalOptions(scenes=("rod",), targets=("A1",), horizons=(5,), methods=("mixed",), episodes=1,
                          seconds=seconds, models=str(models), out=str(tmp_path / "out"))
    with pytest.raises(EvalError, match=r"shorter than one control cycle at 30 Hz: give at least 0\.0333 s"):
        evaluate(load_config(None, []), options, show_progress=False)


def test_one_control_cycle_is_enough_for_an_episode(models, tmp_path):
    options = EvalOptions(scenes=("rod",), targets=("A1",), horizons=(5,), methods=("mixed",), episodes=1,
                          seconds=1 / 30, models=str(models), out=str(tmp_path / "out"))
    summary = evaluate(load_config(None, []), options, show_progress=False)
    assert summary.frames_per_episode == 1
    assert summary.scenes["rod"]["A1"].horizons[5]["mixed"].frames == 1


def test_an_episode_that_faults_is_refused_with_its_setting_and_nothing_is_written(models, tmp_path):
    """Tight position limits: No Optimization's random torque carries the rod past them and the loop faults
    part way. The rest of that episode is FAULT cycles (torque off, nothing perceived); it crashed in
    np.stack, and a trace cut short would have passed for a whole episode."""
    options = EvalOptions(scenes=("rod",), targets=("A1",), horizons=(5,), methods=("mixed",), episodes=1,
                          seconds=3, models=str(models), out=str(tmp_path / "out"))
    config = load_config(None, ["motors.position_min_rad=[-0.05]", "motors.position_max_rad=[0.05]",
                                "motors.position_margin_rad=0.02"])
    with pytest.raises(EvalError, match=r"rod A1 No Optimization, episode 1: the loop faulted after \d+ of 90 "
                                        r"CONTROL cycles: PositionLimitExceeded: actuator 0.*widen them"):
        evaluate(config, options, show_progress=False)
    assert list((tmp_path / "out").iterdir()) == []  # made before the episodes (a bad --out fails first), empty


def test_a_missing_model_is_named_before_any_episode_runs(tmp_path):
    options = EvalOptions(scenes=("rod",), horizons=(10,), methods=("mixed",), episodes=1, seconds=0.2,
                          models=str(tmp_path), out=str(tmp_path / "out"))
    with pytest.raises(EvalError, match=r"rod_T10\.pt is missing.*dnctl train"):
        evaluate(load_config(None, []), options, show_progress=False)
    assert not (tmp_path / "out").exists()  # a refusal leaves no output directory behind


@pytest.mark.parametrize("scene, horizon, datasets, message", [
    ("string", 5, None, r"rod_T5\.pt is not the rod model with T = 5: its metadata says T = 5, trained on "
                        r"recordings of string"),
    ("rod", 10, None, r"rod_T5\.pt is not the rod model with T = 5: its metadata says T = 10, trained on "
                      r"recordings of rod"),
    ("rod", 5, ("rod", "string"), r"trained on recordings of rod, string"),
    ("rod", 5, (), r"trained on no recorded dataset"),
])
def test_a_model_whose_metadata_is_not_what_its_file_name_says_is_refused(tmp_path, scene, horizon, datasets,
                                                                          message):
    """A string model, or a rod model for another T, copied to rod_T5.pt is refused before any episode."""
    from model.export import export_untrained
    from model.loading import DatasetIdentity
    path = tmp_path / "rod_T5.pt"
    if datasets is None:
        export_for(path, scene, horizon)
    else:
        export_untrained(path, horizon=horizon, datasets=tuple(
            DatasetIdentity(f"/data/{name}", "0" * 64, 100, scene=name) for name in datasets))
    options = EvalOptions(scenes=("rod",), targets=("A1",), horizons=(5,), methods=("mixed",), episodes=1,
                          seconds=0.2, models=str(tmp_path), out=str(tmp_path / "out"))
    with pytest.raises(EvalError, match=message):
        evaluate(load_config(None, []), options, show_progress=False)
    assert not (tmp_path / "out").exists()


def test_the_policy_is_refused_when_its_model_is_not_the_setting_s(tmp_path):
    """The same check where the model is loaded for a setting (run_setting)."""
    from tools.eval_methods import policy_for
    export_for(tmp_path / "rod_T5.pt", "rod", 10)
    with pytest.raises(EvalError, match=r"rod_T5\.pt is not the rod model with T = 5: its metadata says T = 10"):
        policy_for(load_config(None, []), "rod", 5, "mixed", tmp_path)


def test_a_tiny_evaluation_writes_figures_summary_and_table(models, tmp_path, capsys):
    out = tmp_path / "out"
    status = main(["eval", "--scenes", "rod", "--targets", "A1", "--horizons", "5", "--methods", "mixed,constant",
                   "--episodes", "2", "--seconds", "0.5", "--models", str(models), "--out", str(out),
                   "--no-progress"])
    assert status == 0
    for name in ("rate_rod.png", "episode_rod_A1.png", "target_rod_A1.png", "summary.json", "table.md",
                 "chamfers.npz"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["scenes"]["rod"]["A1"]
    chamfers = np.load(out / "chamfers.npz")
    reference = chamfers["rod_A1_None_none"]
    assert reference.shape == (2, 15) and entry["no_optimization"]["frames"] == 2 * 15
    # th10 is No Optimization's 10th percentile, so its own Rate(th10) is 0.10 up to one frame's share
    assert entry["th10"] == pytest.approx(np.percentile(reference, 10))
    assert entry["no_optimization"]["rate_th10"] == pytest.approx(0.1, abs=1 / reference.size + 1e-9)
    assert list(summary) == ["options", "frames_per_episode", "scenes", "perception", "checks", "models", "machine",
                             "planner"]
    assert summary["planner"]["score_steps"] == "blend" and summary["planner"]["candidates"] == 10
    # what made the numbers: the model run (its weights' digest, the recording it learnt from) and the machine
    (model,) = summary["models"]
    assert model["file"] == "rod_T5.pt" and model["datasets"] == ["0" * 64]
    assert model["weights_sha256"] == weights_sha256(models / "rod_T5.pt")
    assert summary["machine"]["cpus"] >= 1 and summary["machine"]["versions"]["torch"] == torch.__version__
    assert list(entry) == ["description", "pose", "holdable", "th10", "no_optimization", "horizons"]
    assert list(entry["no_optimization"]) == [
        "rate_th10", "rate_th10_per_episode", "chamfer_mean", "chamfer_median", "chamfer_min",
        "above_no_optimization", "largest_shortfall", "shortfall_at_px", "rate_area_gain", "plan_ms_median",
        "plan_ms_p99", "step_improved_fraction", "initialisers", "frames"]
    assert entry["no_optimization"]["step_improved_fraction"] is None
    assert set(summary["checks"][0]) == {"check", "value", "passed"}
    for method in ("mixed", "constant"):
        result = entry["horizons"]["5"][method]
        frames = chamfers[f"rod_A1_5_{method}"]
        assert frames.shape == (2, 15) and result["frames"] == 30
        # Rate(th10): the share of the method's saved frames below the reported th10, pooled and per episode
        assert result["rate_th10"] == pytest.approx(np.mean(frames < entry["th10"]))
        assert result["rate_th10_per_episode"] == pytest.approx(list(np.mean(frames < entry["th10"], axis=1)))
        assert result["chamfer_mean"] == pytest.approx(frames.mean())
        assert set(result["initialisers"]) <= {"constant", "shift"}
    assert any("every optimising curve" in c["check"] for c in summary["checks"])
    printed = capsys.readouterr().out
    assert "| rod | A1 | 5 | Mixed |" in printed and "No Optimization" in printed
    assert f"- rod_T5.pt: weights {model['weights_sha256'][:12]}, trained on 000000000000" in printed
    assert model["steps"] == [5]  # the paper's one-step net
    assert "- planner: candidates 10, constant_candidates 3, alpha 0.25" in printed


def _setting(rate_th10: float, above: bool) -> SettingSummary:
    return SettingSummary(rate_th10=rate_th10, rate_th10_per_episode=(rate_th10,), chamfer_mean=50.0,
                          chamfer_median=50.0, chamfer_min=10.0, above_no_optimization=above, largest_shortfall=0.0,
                          shortfall_at_px=0.0, rate_area_gain=0.1, plan_ms_median=2.0, plan_ms_p99=3.0,
                          step_improved_fraction=0.5, initialisers={"constant": 1}, frames=1)


def _target(horizons) -> TargetSummary:
    return TargetSummary(description="", pose={}, holdable=True, th10=40.0, no_optimization=_setting(0.1, True),
                         horizons=horizons)


def test_a_model_that_predicts_worse_than_copying_is_evaluated_with_a_warning(tmp_path, capsys):
    from model.export import export_untrained
    from model.loading import DatasetIdentity, ValidationMetrics
    poor = ValidationMetrics(samples=35, loss=0.26, chamfer=1029.6, copy_chamfer=647.0, mean_chamfer=900.0)
    export_untrained(tmp_path / "rod_T5.pt", horizon=5, metrics=poor,
                     datasets=(DatasetIdentity("/data/rod", "0" * 64, 100, scene="rod"),))
    quick = ["eval", "--scenes", "rod", "--targets", "A1", "--horizons", "5", "--methods", "constant", "--episodes",
             "1", "--seconds", "0.2", "--models", str(tmp_path), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(quick) == 0  # its check fails (an untrained model): a finding, not an error
    err = capsys.readouterr().err
    assert main(quick + ["--strict"]) == 1  # unless asked for
    assert "--strict: 1 of 1 checks failed" in capsys.readouterr().err
    assert ("rod_T5.pt predicts its held-out images worse than copying the current image (chamfer 1030 px "
            "against 647 px)") in err


def test_a_method_sets_only_its_planner_fields():
    from model.config import PlannerConfig
    from tools.eval_methods import METHODS
    configured = PlannerConfig(method="random", candidates=7, alpha=0.5)
    assert METHODS["mixed"].planner_config(configured) == PlannerConfig(method="mixed", candidates=7, alpha=0.5)
    assert METHODS["shift"].planner_config(PlannerConfig()) == PlannerConfig(method="shift")
    assert METHODS["none"].initialiser is None


def test_checks_follow_the_issue():
    scenes = {"rod": {"A1": _target({10: {"mixed": _setting(0.8, True)}})},
              "string": {"B2": _target({10: {"shift": _setting(0.4, False)}, 15: {"shift": _setting(0.6, True)}})}}
    found = {c.check: c.passed for c in checks(scenes)}
    assert found["rod A1: Rate(th10) with T=10, Mixed >= 0.7"] is True
    assert found["string B2: best Rate(th10) >= 0.5 (T=15 shift)"] is True
    assert found["string B2: every optimising curve above No Optimization"] is False


def test_a_scene_runs_with_the_perception_its_models_were_trained_with(tmp_path):
    from model.config import PerceptionConfig
    from model.export import export_model, make_metadata
    from model.net import DynamicsNet, NetSpec
    from tools.eval_methods import with_model_perception
    for horizon, threshold in ((5, 90), (10, 90), (15, 120)):
        net = DynamicsNet(NetSpec(3, 1, horizon)).eval()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            export_model(net, make_metadata(net, 0.2, perception=PerceptionConfig(threshold=threshold)),
                         tmp_path / f"rod_T{horizon}.pt", verify=False)
    base = load_config(None, [])
    assert with_model_perception(base, tmp_path, "rod", (5, 10)).perception.threshold == 90
    with pytest.raises(EvalError, match=r"different perception settings \(T=5: threshold 90; T=15: threshold 120\)"):
        with_model_perception(base, tmp_path, "rod", (5, 15))
