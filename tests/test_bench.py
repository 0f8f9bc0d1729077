"""The benchmark suite: planning and option errors, the capture cache key, the report, failure isolation, and
a small end-to-end run on one built-in scene (real capture, reconstruction, export, verification)."""

import importlib.util
import json
from pathlib import Path

import pytest

from iaao_twin import cli
from iaao_twin.bench import (PAPER_RESULTS, BenchConfig, BenchItem, _ensure_capture, capture_key, load_paper_results,
                             plan, results_markdown, verify_summary, write_report)
from iaao_twin.errors import UserError


def test_plan_and_option_errors(tmp_path):
    items = plan(BenchConfig("cabinet", tmp_path, variants=["clean", "noise"], seeds=[0, 3]))
    assert [i.run_id for i in items] == ["cabinet-clean-s0", "cabinet-clean-s3", "cabinet-noise-s0",
                                         "cabinet-noise-s3"]
    assert len(plan(BenchConfig("builtin", tmp_path))) >= 6
    with pytest.raises(UserError, match="choose from clean,misalign,noise"):
        plan(BenchConfig("cabinet", tmp_path, variants=["dirty"]))
    with pytest.raises(UserError, match="unknown suite"):
        plan(BenchConfig("no_such_scene", tmp_path))
    with pytest.raises(UserError, match="not in the suite"):
        plan(BenchConfig("builtin", tmp_path, objects=["cabinet", "piano"]))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no PartNet-Mobility assets"):
        plan(BenchConfig(str(tmp_path / "empty"), tmp_path))
    # a bad option is refused before anything is written
    assert cli.main(["bench", "cabinet", "-o", str(tmp_path / "o"), "--views", "1"]) == 2
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit) as e:  # argparse's own error line, exit 2
        cli.main(["bench", "cabinet", "-o", str(tmp_path / "o"), "--seeds", "0,-1"])
    assert e.value.code == 2 and not (tmp_path / "o").exists()


def test_partnet_folder_suite(shared_assets, tmp_path):
    items = plan(BenchConfig(str(shared_assets), tmp_path, objects=["7138", "100015"]))
    assert [i.object for i in items] == ["100015", "7138"]
    assert Path(items[0].source) == (shared_assets / "100015").absolute()
    assert len(plan(BenchConfig(str(shared_assets / "7138"), tmp_path))) == 1


def test_capture_key_depends_on_every_option(tmp_path):
    cfg = BenchConfig("cabinet", tmp_path, views=8, resolution=128)
    it = BenchItem("cabinet", "cabinet", "clean", 0)
    k = capture_key(it, cfg, code="c")
    assert k == capture_key(it, cfg, code="c") and k.startswith("cabinet-clean-s0-")
    others = [capture_key(BenchItem("cabinet", "cabinet", "clean", 1), cfg, code="c"),
              capture_key(BenchItem("cabinet", "cabinet", "noise", 0), cfg, code="c"),
              capture_key(it, BenchConfig("cabinet", tmp_path, views=9, resolution=128), code="c"),
              capture_key(it, cfg, code="changed renderer")]
    assert len({k, *others}) == 5


def test_cached_capture_is_reused(tmp_path):
    cap = tmp_path / "cap"
    (cap / "gt").mkdir(parents=True)
    (cap / "capture.json").write_text("{}")
    (cap / "gt" / "gt.json").write_text("{}")
    cfg = BenchConfig("cabinet", tmp_path)
    rec = _ensure_capture(BenchItem("cabinet", "cabinet", "clean", 0), cfg, cap, tmp_path, {})
    assert rec["cached"] and rec["rc"] == 0 and rec["seconds"] == 0.0


VERIFY_JSON = {"pass": False, "load": {"pass": True}, "sweep": {"pass": False},
               "closed_loop": {"pass": True, "states": {"start": {"depth_mae": 0.0015, "mask_iou": 0.98},
                                                        "end": {"depth_mae": 0.0021, "mask_iou": 0.97}}}}


def test_verify_summary():
    v = verify_summary(VERIFY_JSON)
    assert v["passed"] is False and v["checks"] == {"load": True, "sweep": False, "closed_loop": True}
    assert v["depth_mae_mm"] == pytest.approx({"start": 1.5, "end": 2.1}) and v["mask_iou_min"] == 0.97
    assert verify_summary(None) is None


def _fake_run(obj, seed, axis, ok=True):
    m = {"axis_ang": axis, "axis_pos": 0.01, "part_motion": 0.2, "cd_s": 1.0, "cd_m": 0.5, "cd_w": 0.8,
         "n_gt_moving": 1, "n_pred": 1, "n_matched": 1, "n_missing": 0, "n_missing_allowed": 0, "n_extra": 0}
    return {"object": obj, "source": obj, "variant": "clean", "seed": seed, "run_id": f"{obj}-clean-s{seed}",
            "status": "ok" if ok else "failed", "metrics": m if ok else None,
            "joints": [{"gt": "j0", "type": "revolute", "pred": "p0", "axis_ang": axis, "axis_pos": 0.01,
                        "part_motion": 0.2, "cd_m": 0.5}] if ok else [],
            "missing": [], "extra": [], "failed_stages": [] if ok else ["reconstruct"], "skipped_stages": [],
            "error": None if ok else "error: boom",
            "stages": {"capture": {"seconds": 3.0, "cached": False, "rc": 0},
                       "reconstruct": {"seconds": 10.0, "rc": 0 if ok else 1, "error": None if ok else "error: boom",
                                       "log": "x.log"}},
            "seconds": 13.0, "peak_rss_mb": 900.0, "verify": verify_summary(VERIFY_JSON)}


def test_report_lays_out_ours_beside_the_paper(tmp_path):
    paper = load_paper_results(PAPER_RESULTS)
    if not paper:
        pytest.skip("../shared/reference/paper_results.csv is absent")
    assert paper["IAAO"]["10211"]["axis_ang"] == pytest.approx(0.05) and paper["IAAO"]["103706"]["axis_pos"] is None
    runs = [_fake_run("10211", 0, 0.1), _fake_run("10211", 1, 0.3), _fake_run("cabinet", 0, 0.2, ok=False)]
    results = {"version": "t", "config": {"suite": "s", "variants": ["clean"], "seeds": [0, 1], "views": 8,
                                          "resolution": 64, "jobs": 1},
               "machine": {"cpus": 2}, "wall_seconds": 30.0, "runs": runs}
    md = results_markdown(results, paper)
    assert "| 10211 | clean | 2/2 | 1/1 / 1/1 | 0.200 ± 0.100 |" in md  # mean ± std over the two seeds
    assert "Axis Ang IAAO†" in md and "| 0.050 |" in md  # the paper's Laptop number beside ours
    assert "reported by the IAAO paper" in md and "on its own renders" in md
    assert "| cabinet-clean-s0 | reconstruct | error: boom |" in md
    assert "| FAIL | 1.500 / 2.100 | 0.980 / 0.970 |" in md  # verify figures per state
    write_report(results, tmp_path, PAPER_RESULTS)
    for f in ("results.md", "results.json", "metrics.png", "times.png"):
        assert (tmp_path / f).stat().st_size > 100, f
    assert json.loads((tmp_path / "results.json").read_text())["runs"][2]["status"] == "failed"


def test_failing_objects_are_reported_and_do_not_stop_the_suite(tmp_path, capsys):
    suite = tmp_path / "suite"
    for name in ("broken_a", "broken_b"):
        (suite / name).mkdir(parents=True)
        (suite / name / "mobility.urdf").write_text("<robot name='x'><link name='base'/>")  # truncated XML
    out = tmp_path / "out"
    assert cli.main(["bench", str(suite), "-o", str(out), "--jobs", "2", "--views", "4", "--resolution", "32"]) == 1
    res = json.loads((out / "results.json").read_text())
    assert [r["status"] for r in res["runs"]] == ["failed", "failed"]
    assert all(r["failed_stages"] == ["capture"] and r["error"] for r in res["runs"])
    md = (out / "results.md").read_text()
    assert "broken_a-clean-s0 | capture" in md and "broken_b-clean-s0 | capture" in md
    # a second bench into the same folder is refused without --overwrite
    assert cli.main(["bench", str(suite), "-o", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err


STAGE_MODULES = ("iaao_twin.reconstruct", "iaao_twin.cli_reconstruct", "exporters.cli_export", "exporters.cli_verify")


@pytest.mark.slow
@pytest.mark.skipif(any(importlib.util.find_spec(m) is None for m in STAGE_MODULES),
                    reason="the reconstruct / export / verify commands are not written yet")
def test_small_bench_end_to_end(tmp_path, monkeypatch):
    monkeypatch.delenv("IAAO_TWIN_CACHE", raising=False)
    out = tmp_path / "bench"
    rc = cli.main(["bench", "cabinet", "-o", str(out), "--views", "6", "--resolution", "96", "--stage-timeout", "300"])
    res = json.loads((out / "results.json").read_text())
    (run,) = res["runs"]
    assert run["status"] == "ok", (run.get("failed_stages"), run.get("error"))
    assert rc == 0
    m = run["metrics"]
    assert m["n_gt_moving"] == 2 and all(m[k] is not None for k in ("axis_ang", "part_motion", "cd_s", "cd_w"))
    for stage in ("capture", "reconstruct", "export", "verify", "evaluate"):
        assert run["stages"][stage]["seconds"] > 0 and run["stages"][stage]["peak_rss_mb"] > 10, stage
    assert Path(run["urdf"]).is_file() and Path(run["mjcf"]).is_file()
    md = (out / "results.md").read_text()
    assert "| cabinet | clean | 1/1 |" in md and "## Time and memory per stage" in md
    assert (out / "metrics.png").is_file() and (out / "times.png").is_file()
    assert list((out / "captures").iterdir())  # the capture sits in the cache
    # the ground-truth twin of the same capture scores ~0 everywhere: evaluate end to end on real GT files
    from iaao_twin.evaluate import evaluate
    from iaao_twin.gt_twin import write_gt_twin

    write_gt_twin(Path(run["capture"]), tmp_path / "gt_twin")
    s = evaluate(tmp_path / "gt_twin", Path(run["capture"]) / "gt")["summary"]
    assert (s["n_matched"], s["n_missing"], s["n_extra"]) == (2, 0, 0)
    for k in ("axis_ang", "axis_pos", "part_motion", "cd_s", "cd_m", "cd_w"):
        assert s[k] == pytest.approx(0.0, abs=1e-6), k


def test_error_line_of_a_failed_stage(tmp_path):
    from iaao_twin.bench import _error_line

    log = tmp_path / "x.log"
    log.write_text("step:  50%|#####     | 1/2\rstep:  50%|#####     | 1/2Traceback (most recent call last):\n"
                   '  File "x.py", line 3, in <module>\n    f()\nValueError: bad mesh\n\rstep: 50%')
    assert _error_line(log, 1, 10) == "ValueError: bad mesh (exit code 1)"
    log.write_text("working\nerror: capture folder /x not found\n")
    assert _error_line(log, 2, 10) == "error: capture folder /x not found"
    assert _error_line(log, 124, 10) == "timed out after 10 s"


def test_a_stage_past_its_timeout_is_stopped_and_reported(tmp_path):
    import os

    from iaao_twin.bench import run_stage

    # a real capture cannot finish in half a second (SAPIEN alone takes longer to start)
    rec = run_stage(["capture", "cabinet", "-o", str(tmp_path / "cap")], tmp_path / "capture.log", dict(os.environ),
                    timeout_s=0.5)
    assert rec["rc"] == 124 and rec["error"] == "timed out after 0.5 s"
    assert rec["seconds"] < 20 and not (tmp_path / "cap").exists()
