"""Tests for perception.bench_detector: the latency table, its JSON and the LeafSystem column."""

import json

import pytest

import perception.bench_detector as bench_detector
from perception.bench_detector import bench, main, markdown_table
from perception.inference import bf16_supported


def test_bench_times_every_path_on_the_same_frames():
    rows, systems = bench(mode="rgb", width=0.25, frames=2, warmup=1)
    labels = [r["label"] for r in rows]
    expected = ["eager float32", "fast float32"] + (["fast bfloat16"] if bf16_supported()
                                                    else [])
    assert labels == expected
    for r in rows:
        for key in ("encode_ms", "infer_ms", "postprocess_ms", "total_ms", "first_frame_ms"):
            assert r[key] > 0
        assert r["total_ms"] >= r["infer_ms"]
    assert rows[0]["speedup_infer"] == 1.0 and rows[0]["speedup_total"] == 1.0
    for r in rows[1:]:
        assert r["speedup_infer"] == pytest.approx(rows[0]["infer_ms"] / r["infer_ms"])
    assert systems and systems[0]["precision"] == "float32"
    assert all(s["eval_ms"] > 0 and s["overlay_ms"] > 0 for s in systems)


def test_system_runner_runs_the_network_once_per_new_frame():
    model = bench_detector._bench_model("rgb", 0.25)
    scenes = bench_detector._bench_scenes(2)
    runner = bench_detector._SystemRunner(model, mode="rgb", scenes=scenes)
    for k in range(3):
        runner.step(k)
    assert runner.detector.num_inferences == 3
    # Re-evaluating without a new frame is a cache hit: no network run, so step() checks it.
    runner.detector.candidates_output_port().Eval(runner.context)
    assert runner.detector.num_inferences == 3


def test_main_writes_json_and_the_table(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["--frames", "1", "--widths", "0.25", "--modes", "rgb", "--threads", "1",
                 "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| rgb | 0.25 | eager float32 |" in printed and "LeafSystem Eval ms" in printed
    assert "1 threads" in printed
    payload = json.loads(out.read_text())
    assert payload["threads"] == 1 and payload["frames"] == 1
    assert {r["label"] for r in payload["results"]} >= {"eager float32", "fast float32"}
    assert payload["leafsystem"][0]["via"] in ("eager", "fast")
    table = markdown_table(payload["results"], payload["leafsystem"])
    assert table.count("\n") == len(payload["results"]) + 1


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "python -m perception.bench_detector" in text and "(default: 2)" in text
