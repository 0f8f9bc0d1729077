"""The benchmark suite: capture -> reconstruct -> export -> verify -> evaluate for every object of a suite.

Each stage of each object runs as its own `python -m iaao_twin.cli STAGE ...` child process, so the suite
depends only on the agreed commands and folder formats, one crash cannot take the suite down, and the
child's resource usage (os.wait4) gives each stage's peak memory. `jobs` objects run at once (threads that
each drive one object's child processes).

Captures are cached by their parameters (source, capture options, and a digest of the capture and scene
source code): OUT/captures/<key>, or $IAAO_TWIN_CACHE/captures/<key> when that variable is set.
Per run: OUT/runs/<object>-<variant>-s<seed>/{twin/, logs/}. At the end: OUT/results.json, OUT/results.md
(tables laid out like the paper's, with its reported numbers beside ours where the object matches, labelled
as measured on its own renders), OUT/metrics.png and OUT/times.png.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from . import __version__
from .errors import UserError
from .fsutil import check_output_dir, write_json

REPO = Path(__file__).resolve().parents[1]
VARIANTS = ("clean", "misalign", "noise")
STAGES = ("capture", "reconstruct", "export", "verify", "evaluate")
PAPER_RESULTS = REPO.parent / "shared" / "reference" / "paper_results.csv"


@dataclass
class BenchConfig:
    suite: str  # "builtin", a folder of PartNet-Mobility assets, one asset folder, or a scene name
    out: Path
    jobs: int = 1
    variants: list[str] = field(default_factory=lambda: ["clean"])
    seeds: list[int] = field(default_factory=lambda: [0])
    views: int | None = None  # None: capture's default
    resolution: int | None = None
    objects: list[str] | None = None  # keep only these object names / ids
    noise_mm: float = 1.5  # the noise variant's --depth-noise (mm at 1 m), "like a consumer RGB-D camera"
    misalign_deg: float | None = None  # the misalign variant's angle; None: capture's default
    stage_timeout_s: float = 3600.0
    overwrite: bool = False


@dataclass
class BenchItem:
    object: str  # name shown in tables: scene name or PartNet-Mobility id
    source: str  # what `capture` gets: scene name or asset folder
    variant: str
    seed: int

    @property
    def run_id(self) -> str:
        return f"{self.object}-{self.variant}-s{self.seed}"


# ---------------------------------------------------------------- the suite

def _is_asset(p: Path) -> bool:
    return (p / "mobility.urdf").is_file()


def _scene_names() -> list[str]:
    import scenes

    return list(scenes.scene_names())


def resolve_suite(suite: str, objects: list[str] | None = None) -> list[tuple[str, str]]:
    """[(object name, capture source)] of a suite; UserError for an unknown suite or object."""
    p = Path(suite)
    if suite == "builtin":
        found = [(n, n) for n in _scene_names()]
    elif p.is_dir() and _is_asset(p):
        found = [(p.name, str(p.absolute()))]
    elif p.is_dir():
        found = [(c.name, str(c.absolute())) for c in sorted(p.iterdir()) if c.is_dir() and _is_asset(c)]
        if not found:
            raise UserError(f"suite folder {p} holds no PartNet-Mobility assets (sub-folders with "
                            "mobility.urdf); pass a folder of assets, one asset, a scene name or builtin")
    elif suite in _scene_names():
        found = [(suite, suite)]
    else:
        raise UserError(f"unknown suite {suite!r}: not a folder and not a built-in scene; use builtin, a "
                        f"scene name ({', '.join(_scene_names())}) or a folder of PartNet-Mobility assets")
    if objects:
        names = {n for n, _ in found}
        unknown = [o for o in objects if o not in names]
        if unknown:
            raise UserError(f"--objects {','.join(unknown)} not in the suite; it has: "
                            f"{', '.join(sorted(names))}")
        found = [(n, s) for n, s in found if n in objects]
    return found


def plan(cfg: BenchConfig) -> list[BenchItem]:
    """Every (object, variant, seed) run of the suite, after checking the options."""
    bad = [v for v in cfg.variants if v not in VARIANTS]
    if bad or not cfg.variants:
        raise UserError(f"--variants {','.join(bad) or '(empty)'}: choose from {','.join(VARIANTS)}")
    if not cfg.seeds:
        raise UserError("--seeds is empty; give at least one seed, e.g. --seeds 0")
    if cfg.jobs < 1:
        raise UserError(f"--jobs {cfg.jobs}: use 1 or more parallel objects")
    if cfg.views is not None and cfg.views < 3:
        raise UserError(f"--views {cfg.views}: a capture needs at least 3 views per state")
    if cfg.resolution is not None and cfg.resolution < 16:
        raise UserError(f"--resolution {cfg.resolution}: use at least 16 pixels")
    return [BenchItem(name, src, v, s) for name, src in resolve_suite(cfg.suite, cfg.objects)
            for v in cfg.variants for s in cfg.seeds]


def capture_options(item: BenchItem, cfg: BenchConfig) -> list[str]:
    """The `capture` options of one run (without SOURCE and -o)."""
    opts = ["--seed", str(item.seed)]
    if cfg.views is not None:
        opts += ["--views", str(cfg.views)]
    if cfg.resolution is not None:
        opts += ["--resolution", str(cfg.resolution)]
    if item.variant == "misalign":
        opts += ["--misalign"] + ([] if cfg.misalign_deg is None else [str(cfg.misalign_deg)])
    elif item.variant == "noise":
        opts += ["--depth-noise", str(cfg.noise_mm)]
    return opts


def _code_digest() -> str:
    """Digest of the source that decides what a capture contains (a changed renderer: a new cache key)."""
    h = hashlib.sha256(__version__.encode())
    for folder in ("sim_capture", "scenes"):
        for f in sorted((REPO / folder).glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def capture_key(item: BenchItem, cfg: BenchConfig, code: str | None = None) -> str:
    """Cache folder name of a run's capture: readable prefix + hash of source, options and code."""
    blob = json.dumps({"source": item.source, "options": capture_options(item, cfg),
                       "code": code if code is not None else _code_digest()}, sort_keys=True)
    return f"{item.object}-{item.variant}-s{item.seed}-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"


def capture_cache_dir(out: Path) -> Path:
    env = os.environ.get("IAAO_TWIN_CACHE")
    return (Path(env).expanduser() if env else Path(out)) / "captures"


# ---------------------------------------------------------------- running one object

def run_stage(args: list[str], log: Path, env: dict[str, str], timeout_s: float) -> dict[str, Any]:
    """Run `iaao-twin ARGS` in a child process; wall seconds, exit code, peak RSS (MB), last error line."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        f.write("$ iaao-twin " + " ".join(args) + "\n")
        f.flush()
        proc = subprocess.Popen([sys.executable, "-m", "iaao_twin.cli", *args], stdout=f,
                                stderr=subprocess.STDOUT, env=env, cwd=REPO)
        rc, maxrss_kb = _wait(proc, timeout_s)
    seconds = time.perf_counter() - t0
    error = None if rc == 0 else _error_line(log, rc, timeout_s)
    return {"rc": rc, "seconds": round(seconds, 3), "peak_rss_mb": round(maxrss_kb / 1024, 1), "error": error,
            "log": str(log)}


def _wait(proc: subprocess.Popen, timeout_s: float) -> tuple[int, int]:
    """Wait for the child (killing it after timeout_s); (exit code, ru_maxrss in KB)."""
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                proc.returncode = os.waitstatus_to_exitcode(status)
                return proc.returncode, ru.ru_maxrss
            if time.monotonic() > deadline:
                _kill_tree(proc.pid)
                _, status, ru = os.wait4(proc.pid, 0)
                proc.returncode = -9
                return 124, ru.ru_maxrss
            time.sleep(0.05)
    except BaseException:  # interrupted: never leave a stage running behind the bench
        if proc.returncode is None:
            _kill_tree(proc.pid)
            os.wait4(proc.pid, 0)
            proc.returncode = -9
        raise


def _descendants(pid: int) -> list[int]:
    """Child processes of `pid`, recursively (Linux /proc), e.g. a stage's worker pool."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids = [int(k) for k in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
        for k in kids:
            out += [k, *_descendants(k)]
    return out


def _kill_tree(pid: int) -> None:
    """SIGKILL a stage's process and everything it started (its descendants first, so none is re-parented
    and missed)."""
    import signal

    for p in [*reversed(_descendants(pid)), pid]:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass


_EXC_LINE = re.compile(r"^[A-Za-z_][\w.]*(: .*)?$")


def _error_line(log: Path, rc: int, timeout_s: float) -> str:
    """The line that says why a stage failed: its `error:` line, else the exception of its traceback."""
    if rc == 124:
        return f"timed out after {timeout_s:g} s"
    raw = log.read_text(errors="replace").splitlines()
    lines = [ln.strip() for ln in raw if ln.strip()]
    errs = [ln for ln in lines if ln.startswith("error:") or ln.startswith("iaao-twin: error:")]
    if errs:
        return errs[-1]
    tb = [i for i, ln in enumerate(raw) if "Traceback (most recent call last)" in ln]
    if tb:
        # the exception line is the first unindented line after the traceback's frames
        exc = [ln for ln in raw[tb[-1] + 1:] if ln and not ln[0].isspace() and _EXC_LINE.match(ln)]
        if exc:
            return f"{exc[0]} (exit code {rc})"
    return (lines[-1] if lines else "no output") + f" (exit code {rc})"


def _child_env(jobs: int) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("MUJOCO_GL", "egl")
    # parallel objects share the cores: keep each child's thread pools from oversubscribing them
    if jobs > 1:
        threads = str(max(1, (os.cpu_count() or 1) // jobs))
        for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env.setdefault(k, threads)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _ensure_capture(item: BenchItem, cfg: BenchConfig, cap: Path, logs: Path, env: dict[str, str]) -> dict:
    if (cap / "capture.json").is_file() and (cap / "gt" / "gt.json").is_file():
        return {"rc": 0, "seconds": 0.0, "peak_rss_mb": None, "error": None, "cached": True, "path": str(cap)}
    if cap.exists():  # an incomplete folder from an interrupted run: capture refuses a non-empty -o
        shutil.rmtree(cap)
    rec = run_stage(["capture", item.source, "-o", str(cap), *capture_options(item, cfg)],
                    logs / "capture.log", env, cfg.stage_timeout_s)
    if rec["rc"] != 0 and (cap / "capture.json").is_file():
        rec.update(rc=0, error=None)  # another bench process wrote the same capture first
    return {**rec, "cached": False, "path": str(cap)}


def _verify(twin: Path, cap: Path, logs: Path, env: dict[str, str], timeout_s: float) -> dict[str, Any]:
    """verify exits 1 when a check fails but verify.json is written: that is a result, not a crash."""
    rec = run_stage(["verify", str(twin), "--capture", str(cap)], logs / "verify.log", env, timeout_s)
    rec["checks_failed"] = rec["rc"] == 1 and (twin / "verify.json").is_file()
    if rec["checks_failed"]:
        rec.update(rc=0, error=None)
    return rec


def run_item(item: BenchItem, cfg: BenchConfig, env: dict[str, str]) -> dict[str, Any]:
    """All stages of one run; a failing stage is recorded and the stages that need it are skipped."""
    run_dir = Path(cfg.out) / "runs" / item.run_id
    if run_dir.exists():
        shutil.rmtree(run_dir)
    logs = run_dir / "logs"
    logs.mkdir(parents=True)
    twin = run_dir / "twin"
    cap = capture_cache_dir(cfg.out) / capture_key(item, cfg)
    rec: dict[str, Any] = {**asdict(item), "run_id": item.run_id, "capture": str(cap), "twin": str(twin),
                           "stages": {}}
    stages = rec["stages"]
    stages["capture"] = _ensure_capture(item, cfg, cap, logs, env)
    t = cfg.stage_timeout_s
    if stages["capture"]["rc"] == 0:
        stages["reconstruct"] = run_stage(["reconstruct", str(cap), "-o", str(twin)], logs / "reconstruct.log",
                                          env, t)
    if stages.get("reconstruct", {}).get("rc") == 0:
        stages["export"] = run_stage(["export", str(twin)], logs / "export.log", env, t)
        if stages["export"]["rc"] == 0:
            stages["verify"] = _verify(twin, cap, logs, env, t)
        stages["evaluate"] = run_stage(["evaluate", str(twin), "--gt", str(cap / "gt")], logs / "evaluate.log",
                                       env, t)
    _collect_outputs(rec, twin)
    failed = [s for s in STAGES if s in stages and stages[s]["rc"] != 0]
    skipped = [s for s in STAGES if s not in stages]
    rec["status"] = "ok" if not failed and not skipped else "failed"
    rec["failed_stages"] = failed
    rec["skipped_stages"] = skipped
    rec["error"] = stages[failed[0]]["error"] if failed else None
    peaks = [s["peak_rss_mb"] for s in stages.values() if s.get("peak_rss_mb") is not None]
    rec["peak_rss_mb"] = max(peaks) if peaks else None
    rec["seconds"] = round(sum(s["seconds"] for s in stages.values()), 3)
    return rec


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _collect_outputs(rec: dict[str, Any], twin: Path) -> None:
    """Metrics, verification figures and the reconstruction's own stage timings, where they were written."""
    metrics = _read(twin / "metrics.json")
    rec["metrics"] = metrics.get("summary") if metrics else None
    rec["joints"] = metrics.get("joints", []) if metrics else []
    rec["missing"] = metrics.get("missing", []) if metrics else []
    rec["extra"] = metrics.get("extra", []) if metrics else []
    rec["global_motion"] = metrics.get("global_motion") if metrics else None
    tj = _read(twin / "twin.json")
    rec["reconstruct_timings"] = tj.get("timings", {}) if isinstance(tj, dict) else {}
    rec["verify"] = verify_summary(_read(twin / "verify.json"))
    urdf, mjcf = twin / "urdf" / "model.urdf", twin / "mjcf" / "model.xml"
    rec["urdf"] = str(urdf) if urdf.is_file() else None
    rec["mjcf"] = str(mjcf) if mjcf.is_file() else None


def verify_summary(v: Any) -> dict[str, Any] | None:
    """The figures of verify.json the tables show: overall pass, pass per check, and per state the
    closed-loop depth mean absolute error (mm, capture depth is in metres) and mask IoU."""
    if not isinstance(v, dict):
        return None
    checks = {k: c.get("pass") for k, c in v.items() if isinstance(c, dict) and "pass" in c}
    states = (v.get("closed_loop") or {}).get("states") or {}
    depth = {s: 1000 * st["depth_mae"] for s, st in states.items() if isinstance(st.get("depth_mae"), (int, float))}
    iou = {s: st["mask_iou"] for s, st in states.items() if isinstance(st.get("mask_iou"), (int, float))}
    return {"passed": v.get("pass"), "checks": checks, "depth_mae_mm": depth, "mask_iou": iou,
            "depth_error_mm": max(depth.values()) if depth else None,
            "mask_iou_min": min(iou.values()) if iou else None}


# ---------------------------------------------------------------- the whole suite

def run_bench(cfg: BenchConfig, progress: bool = True) -> dict[str, Any]:
    """Run the suite and write OUT/results.{json,md} and the PNG plots; returns the results dict."""
    from tqdm import tqdm

    items = plan(cfg)
    out = Path(cfg.out)
    check_output_dir(out, cfg.overwrite)
    out.mkdir(parents=True, exist_ok=True)
    env = _child_env(cfg.jobs)
    t0 = time.perf_counter()
    records: dict[str, dict[str, Any]] = {}
    with ThreadPoolExecutor(max_workers=cfg.jobs) as pool, \
            tqdm(total=len(items), desc="bench", unit="run", disable=not progress) as bar:
        futures = {pool.submit(run_item, it, cfg, env): it for it in items}
        for fut in as_completed(futures):
            it = futures[fut]
            try:
                rec = fut.result()
            except Exception as e:  # a bug in the driver itself: report the run, keep the suite going
                rec = {**asdict(it), "run_id": it.run_id, "status": "failed", "error": f"bench: {e!r}",
                       "stages": {}, "failed_stages": ["bench"], "skipped_stages": list(STAGES), "metrics": None}
            records[it.run_id] = rec
            bar.update(1)
            bar.write(_one_line(rec))
    runs = [records[it.run_id] for it in items]
    results = {
        "version": __version__,
        "config": {**asdict(cfg), "out": str(out.absolute())},
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "wall_seconds": round(time.perf_counter() - t0, 1),
        "runs": runs,
    }
    write_report(results, out, PAPER_RESULTS)
    return results


def _one_line(rec: dict[str, Any]) -> str:
    if rec["status"] != "ok":
        return f"{rec['run_id']}: FAILED at {','.join(rec.get('failed_stages') or ['?'])}: {rec.get('error')}"
    m = rec.get("metrics") or {}
    f = lambda k: "-" if m.get(k) is None else f"{m[k]:.3f}"
    return (f"{rec['run_id']}: axis {f('axis_ang')} deg, pos {f('axis_pos')}, motion {f('part_motion')}, "
            f"CD-w {f('cd_w')}, {rec['seconds']:.0f} s")


# ---------------------------------------------------------------- the report: tables and plots

METRIC_KEYS = ("axis_ang", "axis_pos", "part_motion", "cd_s", "cd_m", "cd_w")
METRIC_LABELS = ("Axis Ang", "Axis Pos", "Part Motion", "CD-s", "CD-m", "CD-w")
PAPER_METHODS = ("IAAO", "DigitalTwinArt", "PARIS")
PAPER_NOTE = ("† reported by the IAAO paper (CVPR 2025) on its own renders of these PartNet-Mobility objects "
              "(PARIS's data), not measured here: our renders, views, resolution and joint states differ.")


def load_paper_results(path: Path) -> dict[str, dict[str, dict[str, float | None]]]:
    """{method: {pm_id or "All": {metric: value}}} from paper_results.csv (comment lines skipped)."""
    import csv

    path = Path(path)
    if not path.is_file():
        return {}
    rows = csv.DictReader(ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#"))
    table: dict[str, dict[str, dict[str, float | None]]] = {}
    for r in rows:
        key = r["pm_id"] or r["object"]
        table.setdefault(r["method"], {})[key] = {
            **{k: (float(r[k]) if r.get(k) not in (None, "") else None) for k in METRIC_KEYS},
            "object": r["object"]}
    return table


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "pass" if v else "FAIL"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown_table(headers: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _mean_std(values: list[float | None]) -> str:
    import numpy as np

    vals = [v for v in values if v is not None]
    if not vals:
        return "–"
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{np.mean(vals):.3f} ± {np.std(vals):.3f}"


def aggregate(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (object, variant): the runs over seeds, in suite order."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["object"], r["variant"]), []).append(r)
    return [{"object": o, "variant": v, "runs": rs} for (o, v), rs in groups.items()]


def _joint_counts(rs: list[dict[str, Any]]) -> str:
    ms = [r["metrics"] for r in rs if r.get("metrics")]
    if not ms:
        return "–"
    # "−3 (2 allowed)": three GT joints missing, two of them small or symmetric (metrics.allowed_missing)
    allowed = lambda m: f" ({m['n_missing_allowed']} allowed)" if m["n_missing_allowed"] else ""
    return " / ".join(f"{m['n_matched']}/{m['n_gt_moving']}"
                      + (f" −{m['n_missing']}{allowed(m)}" if m["n_missing"] else "")
                      + (f" +{m['n_extra']}" if m["n_extra"] else "") for m in ms)


def accuracy_table(runs: list[dict[str, Any]], paper: dict) -> str:
    """Our metrics per object (mean ± std over seeds), the paper's beside where the PartNet-Mobility id matches."""
    iaao = paper.get("IAAO", {})
    with_paper = any(r["object"] in iaao for r in runs)
    headers = ["Object", "Variant", "Runs ok", "Joints matched/GT", *METRIC_LABELS]
    if with_paper:
        headers += [f"{lab} IAAO†" for lab in METRIC_LABELS]
    rows = []
    for g in aggregate(runs):
        rs = g["runs"]
        ok = sum(r["status"] == "ok" for r in rs)
        row = [g["object"], g["variant"], f"{ok}/{len(rs)}", _joint_counts(rs)]
        row += [_mean_std([(r.get("metrics") or {}).get(k) for r in rs]) for k in METRIC_KEYS]
        if with_paper:
            ref = iaao.get(g["object"])
            row += [None if ref is None else ref[k] for k in METRIC_KEYS]
        rows.append(row)
    mean = ["**mean (ours)**", "", f"{sum(r['status'] == 'ok' for r in runs)}/{len(runs)}", ""]
    mean += [_mean_std([(r.get("metrics") or {}).get(k) for r in runs]) for k in METRIC_KEYS]
    rows.append(mean + ([""] * len(METRIC_KEYS) if with_paper else []))
    return markdown_table(headers, rows)


def paper_reference_table(paper: dict) -> str:
    rows = [[f"{m} (paper, all PARIS objects)†", *[paper[m]["All"][k] for k in METRIC_KEYS]]
            for m in PAPER_METHODS if "All" in paper.get(m, {})]
    return markdown_table(["Method", *METRIC_LABELS], rows) if rows else ""


def joints_table(runs: list[dict[str, Any]]) -> str:
    rows = []
    for r in runs:
        for j in r.get("joints") or []:
            rows.append([r["run_id"], j["gt"], j["type"], j["pred"], j["axis_ang"], j["axis_pos"],
                         j["part_motion"], j["cd_m"]])
        rows += [[r["run_id"], m["gt"], m["type"], "**missing**", None, None, None, None]
                 for m in r.get("missing") or []]
        rows += [[r["run_id"], "**extra**", x["type"], x["pred"], None, None, None, None]
                 for x in r.get("extra") or []]
    if not rows:
        return "No joint was evaluated."
    return markdown_table(["Run", "GT joint", "Type", "Predicted", "Axis Ang", "Axis Pos", "Part Motion", "CD-m"],
                          rows)


def timing_table(runs: list[dict[str, Any]]) -> str:
    rows = []
    for r in runs:
        st = r.get("stages") or {}
        cap = st.get("capture", {})
        sec = lambda x: None if x is None else f"{x:.1f}"
        cells = [("cached" if cap.get("cached") else sec(cap.get("seconds")))]
        cells += [sec(st.get(s, {}).get("seconds")) for s in STAGES[1:]]
        v = r.get("verify") or {}
        rss = r.get("peak_rss_mb")
        rows.append([r["run_id"], *cells, sec(r.get("seconds")), None if rss is None else f"{rss:.0f}",
                     v.get("passed"), _per_state(v.get("depth_mae_mm")), _per_state(v.get("mask_iou"))])
    return markdown_table(["Run", *[f"{s} s" for s in STAGES], "total s", "peak RSS MB", "verify",
                           "closed-loop depth MAE mm (start / end)", "mask IoU (start / end)"], rows)


def _per_state(d: dict[str, float] | None) -> str | None:
    if not d:
        return None
    return " / ".join(f"{d[s]:.3f}" for s in ("start", "end") if s in d)


def failures_table(runs: list[dict[str, Any]]) -> str:
    rows = []
    for r in runs:
        for s in r.get("failed_stages") or []:
            st = (r.get("stages") or {}).get(s, {})
            err = (st.get("error") or r.get("error") or "").replace("|", "\\|")
            rows.append([r["run_id"], s, err, st.get("log", "")])
        if r.get("skipped_stages"):
            rows.append([r["run_id"], ",".join(r["skipped_stages"]), "skipped: a stage it needs failed", ""])
    return markdown_table(["Run", "Stage", "Error", "Log"], rows) if rows else "No failures."


def results_markdown(results: dict[str, Any], paper: dict) -> str:
    cfg, runs = results["config"], results["runs"]
    n_ok = sum(r["status"] == "ok" for r in runs)
    parts = [
        "# iaao-twin benchmark",
        "",
        f"Suite `{cfg['suite']}`; variants {', '.join(cfg['variants'])}; seeds {', '.join(map(str, cfg['seeds']))}; "
        f"views {cfg['views'] or 'capture default'}; resolution {cfg['resolution'] or 'capture default'}; "
        f"{n_ok}/{len(runs)} runs complete; {results['wall_seconds']:.0f} s wall with {cfg['jobs']} job(s) on "
        f"{results['machine']['cpus']} CPU(s); iaao-twin {results['version']}.",
        "",
        "Units: Axis Ang degrees; Axis Pos 0.1 object units (revolute only); Part Motion degrees (revolute) or "
        "object units (prismatic); CD x1000 squared L2 at the start state (CD-s static, CD-m moving, "
        "CD-w whole). Values are means over a run's matched joints, then mean ± std over seeds. "
        "Joints: matched/GT moving, −missing, +extra.",
        "",
        "## Accuracy (ours, on our renders)",
        "",
        accuracy_table(runs, paper),
        "",
    ]
    ref = paper_reference_table(paper)
    if ref:
        parts += ["## Reference: reported by the paper on its own renders", "", ref, "", PAPER_NOTE, ""]
    parts += ["## Per joint", "", joints_table(runs), "",
              "## Time and memory per stage", "",
              "Wall seconds of each stage's `iaao-twin` child process (interpreter start and imports included); "
              "peak RSS = the largest child of the run.", "",
              timing_table(runs), "",
              "## Failures", "", failures_table(runs), "",
              "## Plots", "", "![metrics per object](metrics.png)", "", "![time per stage](times.png)", ""]
    return "\n".join(parts)


def plot_metrics(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = [r["run_id"] for r in runs]
    fig, axes = plt.subplots(2, 3, figsize=(max(9, 0.5 * len(ids) + 6), 6.5))
    for ax, k, lab in zip(axes.flat, METRIC_KEYS, METRIC_LABELS):
        vals = [(r.get("metrics") or {}).get(k) for r in runs]
        ax.bar(range(len(ids)), [0 if v is None else v for v in vals],
               color=["tab:blue" if v is not None else "lightgrey" for v in vals])
        ax.set_title(lab)
        ax.set_xticks(range(len(ids)), ids, rotation=60, ha="right", fontsize=7)
    fig.suptitle("metrics per run (grey: not available)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_times(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = [r["run_id"] for r in runs]
    fig, ax = plt.subplots(figsize=(8, max(2.5, 0.4 * len(ids) + 1.5)))
    left = [0.0] * len(ids)
    for s in STAGES:
        secs = [float((r.get("stages") or {}).get(s, {}).get("seconds") or 0.0) for r in runs]
        ax.barh(range(len(ids)), secs, left=left, label=s)
        left = [a + b for a, b in zip(left, secs)]
    ax.set_yticks(range(len(ids)), ids, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("wall seconds")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("time per stage")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _replace_into(path: Path, write) -> None:
    """Write through a temporary sibling, then rename: a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)


def write_report(results: dict[str, Any], out: Path, paper_csv: Path) -> None:
    """OUT/results.json, OUT/results.md, OUT/metrics.png, OUT/times.png."""
    out = Path(out)
    paper = load_paper_results(paper_csv)
    _replace_into(out / "results.json", lambda p: write_json(p, results))
    _replace_into(out / "metrics.png", lambda p: plot_metrics(results["runs"], p))
    _replace_into(out / "times.png", lambda p: plot_times(results["runs"], p))
    _replace_into(out / "results.md", lambda p: p.write_text(results_markdown(results, paper)))
