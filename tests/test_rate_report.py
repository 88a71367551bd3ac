"""`dnctl rate-report`: control runs (control-report directories) against a recording as No Optimization:
th10 and Rate(th10) from the recorded frames' chamfers, refusals of runs that cannot be compared."""
from __future__ import annotations

import json

import numpy as np
import pytest

from model.dataset import open_dataset
from model.perception import chamfer
from tests.test_dataset import S, write
from tools.cli import main
from tools.control_run import ControlImage, ControlRun, RunSetting, save_run


def target_mask(row: int = 4) -> np.ndarray:
    mask = np.zeros((S, S), np.uint8)
    mask[row:row + 2, 2:S - 2] = 255
    return mask


def make_run(path, chamfers, target=None, images=True, source=None, perception=None):
    """A control-report directory whose cycles have these chamfers and whose images show ``target``; source,
    perception: the set-up it ran on (None: a run of a daemon that did not say)."""
    target = target_mask() if target is None else target
    cycles = [{"time": 0.1 * (k + 1), "index": k, "mode": "CONTROL", "chamfer": c, "torque": [0.0],
               "plan_ms": 1.0, "loss_before": 0.2, "loss_after": 0.1, "initialiser": "constant", "overruns": 0}
              for k, c in enumerate(chamfers)]
    shown = [ControlImage(0.1, target, target, None), ControlImage(0.2, target, target, target)] if images else []
    setting = RunSetting(model_path="/m.pt", horizon=10, method="mixed", camera="sim", motors="sim", scene="rod",
                         tau_max=(0.2,), rate_hz=30.0, image_size=target.shape[0], target_png=None, seconds_asked=1.0,
                         source=source, perception=perception)
    save_run(path, ControlRun(start=0.0, start_index=0, cycles=cycles, images=shown), setting)
    return path


def test_the_baseline_chamfers_are_the_paper_s_chamfer_of_every_frame():
    from model.perception import chamfers_to
    rng = np.random.default_rng(3)
    frames = (rng.random((20, S, S)) > 0.8).astype(np.uint8)
    frames[4] = 0  # an empty frame too
    expected = [chamfer(f, target_mask()) for f in frames]
    assert chamfers_to(target_mask(), frames).tolist() == expected


def test_th10_and_rates_come_from_the_recorded_frames_chamfers(tmp_path, capsys):
    recording = tmp_path / "rec"
    write(recording, range(60), m=1)
    frames = open_dataset(recording).binary
    expected = np.array([chamfer(f, target_mask()) for f in frames])
    th10 = float(np.percentile(expected, 10))
    good = make_run(tmp_path / "good", [th10 / 2] * 30)  # every frame below th10
    poor = make_run(tmp_path / "poor", [th10 * 3] * 29 + [None])  # none below; a cycle without chamfer
    out = tmp_path / "out"
    assert main(["rate-report", str(good), str(poor), "--baseline", str(recording), "--out", str(out)]) == 0
    report = json.loads((out / "rate.json").read_text())
    assert report["th10"] == pytest.approx(th10) and report["baseline_frames"] == 60
    by_name = {r["name"]: r for r in report["runs"]}
    assert [list(r) for r in report["runs"]] == [FIGURE_KEYS] * 2  # rate.json entries as before
    assert by_name["good"]["rate_th10"] == 1.0 and by_name["good"]["largest_shortfall"] == 0.0
    assert by_name["poor"]["rate_th10"] == 0.0 and by_name["poor"]["frames"] == 29
    assert by_name["poor"]["largest_shortfall"] > 0.5  # the baseline's curve is far above it
    assert (out / "rate.png").stat().st_size > 5_000
    err = capsys.readouterr().err
    assert "good: Rate(th10) 1.00" in err and "above No Optimization's everywhere" in err


def test_runs_toward_other_targets_or_sizes_are_refused_saying_why(tmp_path, capsys):
    recording = tmp_path / "rec"
    write(recording, range(10), m=1)
    one = make_run(tmp_path / "one", [10.0])
    other = make_run(tmp_path / "other", [10.0], target=target_mask(row=9))
    assert main(["rate-report", str(one), str(other), "--baseline", str(recording), "--out", str(tmp_path / "o")]) == 2
    assert "another target than" in capsys.readouterr().err
    big = make_run(tmp_path / "big", [10.0], target=np.pad(target_mask(), ((0, S), (0, S))))
    assert main(["rate-report", str(big), "--baseline", str(recording), "--out", str(tmp_path / "o")]) == 2
    assert f"its images are {S} px, the runs' {2 * S} px" in capsys.readouterr().err
    assert main(["rate-report", str(tmp_path), "--baseline", str(recording), "--out", str(tmp_path / "o")]) == 2
    assert "no cycles.jsonl (not a `dnctl control-report` directory?)" in capsys.readouterr().err
    blind = make_run(tmp_path / "blind", [10.0], images=False)
    assert main(["rate-report", str(blind), "--baseline", str(recording), "--out", str(tmp_path / "o")]) == 2
    assert "the run has no images, so its target is unknown" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_baseline_of_another_set_up_is_refused_and_a_short_one_noted(tmp_path, capsys):
    """The runs' summary.json says what they ran on (the daemon's status): a recording of another scene, or
    with other perception settings (another threshold: other images), is no baseline for them."""
    import dataclasses

    from model.config import PerceptionConfig
    from model.recording_metadata import RecordingMetadata

    recording = tmp_path / "rec"
    write(recording, range(10), m=1, metadata=RecordingMetadata(source="rod", perception=PerceptionConfig()))
    same = dataclasses.asdict(PerceptionConfig())
    out = str(tmp_path / "o")
    ok = make_run(tmp_path / "ok", [10.0], source="rod", perception=same)
    assert main(["rate-report", str(ok), "--baseline", str(recording), "--out", out]) == 0
    assert "note: the baseline holds 10 frames: th10 from so few random-torque frames is noisy" in \
        capsys.readouterr().err
    string = make_run(tmp_path / "string", [10.0], source="string", perception=same)
    assert main(["rate-report", str(string), "--baseline", str(recording), "--out", out]) == 2
    assert f"{recording}: recorded from rod, the runs from string" in capsys.readouterr().err
    flow = make_run(tmp_path / "flow", [10.0], source="rod", perception={**same, "flow_scale": 2.0, "extra": 1})
    assert main(["rate-report", str(ok), str(flow), "--baseline", str(recording), "--out", out]) == 0  # same images
    capsys.readouterr()
    other = make_run(tmp_path / "other", [10.0], source="rod", perception={**same, "threshold": 60, "flow_scale": 2.0,
                                                                           "blur_kernel": 5})
    assert main(["rate-report", str(other), "--baseline", str(recording), "--out", out]) == 2
    assert ("recorded with other perception settings than the runs' daemon had: blur_kernel 3 (runs: 5), "
            "threshold 105 (runs: 60); its binary images") in capsys.readouterr().err
    assert main(["rate-report", str(ok), str(other), "--baseline", str(recording), "--out", out]) == 2
    assert "other: run on another set-up" in capsys.readouterr().err


FIGURE_KEYS = ["name", "frames", "rate_th10", "chamfer_median", "largest_shortfall", "shortfall_at_px"]


def test_rate_report_and_experiment_share_the_figures_and_keep_their_json_entries():
    from tools.cmd_experiment import SettingRate
    from tools.rate_metrics import RateFigures, rate_figures

    baseline = np.arange(100, dtype=np.float64)
    figures = rate_figures(np.array([1.0, 2.0, 50.0]), baseline, 10.0)
    assert (figures.frames, figures.rate_th10, figures.chamfer_median) == (3, 2 / 3, 2.0)
    assert isinstance(figures, RateFigures) and figures.largest_shortfall > 0
    entry = SettingRate(model="rod_T5", horizon=5, method="mixed", episodes=2, figures=figures).to_json()
    assert list(entry) == ["model", "horizon", "method", "episodes", *FIGURE_KEYS[1:]]
    assert entry["rate_th10"] == figures.rate_th10
