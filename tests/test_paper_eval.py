"""`make eval` (bench/paper_eval.py) end to end on a tiny run: record, train without a time budget, evaluate;
a second run reuses the recording and the finished models."""
import json

import pytest

from bench.paper_eval import main


def test_a_tiny_paper_evaluation_runs_and_a_second_run_reuses_its_work(tmp_path, capsys):
    options = ["--out", str(tmp_path), "--scenes", "rod", "--horizons", "5", "--frames", "300", "--epochs", "2",
               "--validation-chunk-s", "1", "--episodes", "1", "--seconds", "0.3", "--jobs", "1"]
    assert main(options) == 0
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert summary["options"]["horizons"] == [5] and set(summary["scenes"]["rod"]) == {"A1", "A2"}
    model = tmp_path / "models" / "rod_T5.pt"
    assert "trained 2 epochs" in (tmp_path / "models" / "rod_T5.log").read_text()
    capsys.readouterr()
    assert main(options) == 0
    assert "300 frames, reused" in capsys.readouterr().out
    runs = (tmp_path / "models" / "rod_T5.log").read_text().split("frames from 1 recording")[1:]
    assert len(runs) == 2 and "trained 2 epochs (2 from the checkpoint)" in runs[1]  # nothing trained again
    held_out = [next(line for line in run.splitlines() if line.startswith("held out")) for run in runs]
    assert held_out[0] == held_out[1] and model.exists()  # the same model, from the finished checkpoint


@pytest.mark.parametrize("option, value, message", [("--horizons", "5,ten", "comma-separated integers"),
                                                     ("--scenes", "rod,rope", "unknown scene"),
                                                     ("--horizons", "0", "horizons must be >= 1")])
def test_bad_scenes_or_horizons_are_refused_before_any_work(tmp_path, capsys, option, value, message):
    with pytest.raises(SystemExit) as refused:
        main(["--out", str(tmp_path / "out"), option, value])
    assert refused.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing recorded or trained
