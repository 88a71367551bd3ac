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


def test_the_weights_are_compared_with_the_documented_runs():
    from bench.paper_eval import DOCUMENTED_RUNS, documented_match

    (run,) = DOCUMENTED_RUNS
    full = {name: digest + "0" * 52 for name, digest in run.weights.items()}  # 64 hex digits, as computed
    assert f"the same as the documented run on {run.machine} for all 6 models" in documented_match(full)
    rod_only = {name: digest for name, digest in full.items() if name.startswith("rod")}
    assert "for all 3 models" in documented_match(rod_only)  # `--scenes rod`: the models it made
    one_other = {**full, "string_T15.pt": "f" * 64}
    assert "5 of 6 models as in the documented run" in documented_match(one_other)
    assert "(rod_T5.pt, rod_T10.pt, rod_T15.pt, string_T5.pt, string_T10.pt); the others differ" in \
        documented_match(one_other)
    assert "not those of a documented run" in documented_match({name: "f" * 64 for name in full})
