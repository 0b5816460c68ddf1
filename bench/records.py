"""Benchmark records: one JSON file per run, markdown tables, plots, comparisons.

A record (schema ``lscem-bench/1``) holds the run's context -- commit and dirty flag,
date, platform, CPU, device and PoCL version, the phantom model version
(``phantom_version``: lscem.phantom.PHANTOM_VERSION), the native compiler, the FPGA model's
assumptions -- and one entry per benchmark (see :mod:`lscem.bench.lifecycle`): every
parameter and ``-D`` value, every repetition in ms, median/min/max, the validation
against the reference and the model's prediction.  PoCL figures carry the label
"CPU emulation (PoCL)"; model figures "FPGA model (prediction, not a measurement)".
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import re
import subprocess
from pathlib import Path
from typing import Iterable

__all__ = ["SCHEMA", "RECORDS_DIR", "output_dir", "REQUIRED_FIELDS", "ENTRY_FIELDS", "git_info", "platform_info",
           "new_record", "write_record", "load_record", "markdown_table", "plot_records",
           "compare_records", "format_compare"]

SCHEMA = "lscem-bench/1"
#: The committed example records ship here (bench/records/); new records are written to
#: :func:`output_dir` instead, never into the installed package.
RECORDS_DIR = Path(__file__).resolve().parent / "records"


def output_dir() -> Path:
    """Where a run writes its record by default: ``lscem-out/bench/`` under the current
    folder, like every other output of lscem."""
    return Path.cwd() / "lscem-out" / "bench"
REQUIRED_FIELDS = ("schema", "suite", "created", "git", "platform", "device", "native",
                   "model", "settings", "results", "skipped", "wall_s")
ENTRY_FIELDS = ("name", "kind", "group", "label", "params", "metric", "unit", "status",
                "reps", "median", "min", "max", "validation")


def _run(args, cwd=None) -> str | None:
    try:
        r = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def git_info(path: Path | None = None) -> dict:
    """Commit, dirty flag and branch of the source tree (None where there is no git)."""
    cwd = str(path or Path(__file__).resolve().parent)
    commit = _run(["git", "rev-parse", "HEAD"], cwd)
    if commit is None:
        return {"commit": None, "dirty": None, "branch": None}
    status = _run(["git", "status", "--porcelain"], cwd)
    return {"commit": commit, "dirty": bool(status) if status is not None else None,
            "branch": _run(["git", "rev-parse", "--abbrev-ref", "HEAD"], cwd),
            "dirty_files": len(status.splitlines()) if status else 0}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def platform_info() -> dict:
    import numpy

    info = {"python": platform.python_version(), "os": platform.platform(),
            "machine": platform.machine(), "hostname": platform.node(),
            "cpu_model": _cpu_model(), "cpu_count": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "numpy": numpy.__version__}
    try:
        from .native import cpu_flags

        fl = cpu_flags()
        info["cpu_flags"] = sorted(f for f in fl if re.match(r"(avx|fma|sse4)", f))
    except Exception:  # pragma: no cover
        info["cpu_flags"] = []
    try:
        import pyopencl

        info["pyopencl"] = pyopencl.VERSION_TEXT
    except Exception:  # pragma: no cover
        pass
    try:
        from importlib.metadata import version

        info["pocl_binary_distribution"] = version("pocl-binary-distribution")
    except Exception:
        info["pocl_binary_distribution"] = None
    for k in ("POCL_MAX_PTHREAD_COUNT", "OMP_NUM_THREADS", "PYOPENCL_CTX"):
        if os.environ.get(k):
            info.setdefault("env", {})[k] = os.environ[k]
    return info


def device_info(rt) -> dict:
    d = rt.info.as_dict()
    m = re.search(r"PoCL (\d+\.\d+[\w.-]*)", d.get("platform_version", ""), re.I)
    d["pocl_version"] = m.group(1) if m else None
    return d


def new_record(suite: str, *, device: dict, native: dict, settings: dict) -> dict:
    from . import model
    import lscem
    from lscem.phantom import PHANTOM_VERSION

    return {"schema": SCHEMA, "suite": suite, "lscem_version": lscem.__version__,
            "phantom_version": PHANTOM_VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "git": git_info(), "platform": platform_info(), "device": device, "native": native,
            "model": model.describe(), "settings": settings, "results": [], "skipped": [],
            "wall_s": None,
            "labels": {"pocl": "CPU emulation (PoCL): not FPGA performance",
                       "native": "native C on the host CPU",
                       "model": model.MODEL_LABEL}}


def default_path(record: dict) -> Path:
    stamp = record["created"].replace(":", "").replace("-", "").replace("+0000", "Z")
    commit = (record.get("git") or {}).get("commit") or "nogit"
    return output_dir() / f"{record['suite']}-{stamp}-{commit[:8]}.json"


def write_record(record: dict, path: str | Path | None = None) -> Path:
    p = Path(path) if path else default_path(record)
    if p.suffix != ".json" and (p.is_dir() or not p.suffix):
        p.mkdir(parents=True, exist_ok=True)
        p = p / default_path(record).name
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1, default=_json_default) + "\n")
    os.replace(tmp, p)
    return p


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    return str(o)


def load_record(path: str | Path) -> dict:
    rec = json.loads(Path(path).read_text())
    if rec.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a lscem benchmark record (schema {rec.get('schema')!r})")
    return rec


# ------------------------------------------------------------------- table
def _fmt(v, nd=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        if v == 0:
            return "0"
        a = abs(v)
        if a >= 100:
            return f"{v:.0f}"
        if a >= 1:
            return f"{v:.{max(nd - 2, 1)}f}"
        return f"{v:.{nd}g}"
    return str(v)


def _baseline_key(e: dict):
    p = e.get("params", {})
    return (p.get("mode"), p.get("dtype"), tuple(p.get("shape") or ()), tuple(p.get("size") or ()),
            tuple(p.get("rotate") or ()))


def markdown_table(records: Iterable[dict], *, groups: Iterable[str] | None = None) -> str:
    """A markdown table of every entry of the records (one section per record)."""
    out = []
    for rec in records:
        res = rec.get("results", [])
        if groups:
            gs = set(groups)
            res = [e for e in res if e.get("group") in gs]
        native = {}
        for e in res:
            if e.get("kind") == "native" and e.get("params", {}).get("vectorised") \
                    and e.get("params", {}).get("threads", 0) == 0 and e.get("median"):
                native[_baseline_key(e)] = e["median"]
        dev = rec.get("device", {})
        git = rec.get("git", {})
        out.append(f"### {rec.get('suite')} suite, {rec.get('created')}, commit "
                   f"{(git.get('commit') or 'none')[:10]}{' (dirty)' if git.get('dirty') else ''}")
        out.append("")
        out.append(f"Device: {dev.get('device')} [{dev.get('platform_version')}]; CPU "
                   f"{rec.get('platform', {}).get('cpu_model')} x{rec.get('platform', {}).get('cpu_count')}. "
                   "PoCL times are CPU emulation, model columns a prediction (see the model's assumptions).")
        out.append("")
        out.append("| benchmark | label | median ms [min–max] | Msamples/s | vs native C | "
                   "volume B/voxel, reads/words per sample | "
                   "validation err | S10 model fps | U280 model fps | status |")
        out.append("|---|---|---|---|---|---|---|---|---|---|")
        for e in res:
            med = e.get("median")
            ms = f"{_fmt(med)} [{_fmt(e.get('min'))}–{_fmt(e.get('max'))}]" if med else "–"
            thr = e.get("msamples_per_s", {}).get("median") if isinstance(e.get("msamples_per_s"), dict) else None
            if e.get("kind") == "paired" and med:
                ot = e.get("other_times", {})
                a, b = ot.get("a_ms", {}).get("median"), ot.get("b_ms", {}).get("median")
                ms = (f"A {_fmt(a)} / B {_fmt(b)} ms; A/B = {med:.2f} [{e['min']:.2f}–{e['max']:.2f}]")
                am = (e.get("a_msamples_per_s") or {}).get("median")
                thr = f"A {_fmt(am)} / B {_fmt(e.get('b_msamples_per_s'))}"
            ratio = "–"
            b = native.get(_baseline_key(e))
            if b and med and e.get("kind") in ("render", "native"):
                ratio = f"{b / med:.2f}x"
            v = e.get("validation") or {}
            err = _fmt(v.get("error")) if v else "–"
            m = e.get("model") or {}
            s10 = _fmt(m.get("stratix10", {}).get("fps")) if m else "–"
            u280 = _fmt(m.get("alveo-u280", {}).get("fps")) if m else "–"
            out.append(f"| {e.get('name')} | {e.get('label', '')} | {ms} | {_fmt(thr)} | {ratio} | "
                       f"{_layout_cell(e)} | {err} | {s10} | {u280} | {e.get('status')} |")
        for s in rec.get("skipped", []):
            out.append(f"| {s.get('name')} | skipped | – | – | – | – | – | – | – | {s.get('reason')} |")
        out.append("")
        out.append("'vs native C': native vectorised C time / this time for the same mode, "
                   "dtype, volume, image and view (>1: faster than native C).")
        out.append("")
        out.extend(_live_goal_table(res))
    return "\n".join(out)


def _live_goal_table(res) -> list:
    """The accumulative live image's goal figures (bench/accumulate_bench.py), if any."""
    rows = [e for e in res if e.get("kind") == "accumulate-live" and e.get("median")]
    if not rows:
        return []
    out = ["Accumulative update, one slice per update over a whole acquisition (kernel ms "
           "from profiling events; goals: median <= 5 ms, late / early <= 1.1, "
           "full / update >= 30):", "",
           "| live update | layout | median update ms | slices 2-6 | last 5 | late / early | "
           "full re-render ms | full / update | device MiB | update wall - kernel ms |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for e in rows:
        out.append(f"| {e['name']} | {e.get('layout')} | {_fmt(e['median'])} | "
                   f"{_fmt(e.get('early_ms'))} | {_fmt(e.get('late_ms'))} | "
                   f"{e.get('flatness', float('nan')):.2f} | {_fmt(e.get('full_ms'))} | "
                   f"{e.get('full_over_update', float('nan')):.1f} | "
                   f"{(e.get('device_bytes') or 0) / 2**20:.1f} | {_fmt(e.get('read_ms'))} |")
    out.append("")
    return out


def _layout_cell(e: dict) -> str:
    """A render row's volume layout: device bytes per voxel, the reads and words one
    sample makes by the kernel's table, and (instrumented rows) as counted."""
    lay = e.get("volume_layout")
    if not lay:
        return "–"
    cell = (f"{lay['layout']}: {_fmt(lay.get('bytes_per_voxel'))} B, "
            f"{lay.get('reads_per_sample')} / {lay.get('words_per_sample')}")
    acc = e.get("access") or {}
    if "volume_reads_per_sample" in acc:
        words = acc.get("volume_bytes_per_sample")
        item = {"uint8": 1, "uint16": 2, "float32": 4}.get(e.get("params", {}).get("dtype"), 0)
        cell += f" (counted {_fmt(acc['volume_reads_per_sample'])}"
        cell += f" / {_fmt(words / item)})" if words is not None and item else ")"
    return cell


# ------------------------------------------------------------------- plots
def plot_records(records: list[dict], outdir: str | Path) -> list[Path]:
    """PNG plots (Agg): throughput per render/native entry, and one plot per scaling
    group (median ms with min/max bars against the varied parameter)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    files = []
    for ri, rec in enumerate(records):
        tag = f"{rec.get('suite')}-{ri}" if len(records) > 1 else str(rec.get("suite"))
        res = [e for e in rec.get("results", []) if e.get("median")]
        thr = [e for e in res if isinstance(e.get("msamples_per_s"), dict)
               and e.get("group") in ("matrix", "native", "skip", "dtype")]
        if thr:
            fig, ax = plt.subplots(figsize=(8, max(3, 0.22 * len(thr) + 1)))
            names = [e["name"] for e in thr]
            med = [e["msamples_per_s"]["median"] for e in thr]
            lo = [max(m - e["msamples_per_s"]["min"], 0) for m, e in zip(med, thr)]
            hi = [max(e["msamples_per_s"]["max"] - m, 0) for m, e in zip(med, thr)]
            colours = ["tab:orange" if e["kind"] == "native" else "tab:blue" for e in thr]
            ax.barh(range(len(thr)), med, xerr=[lo, hi], color=colours)
            ax.set_yticks(range(len(thr)), names, fontsize=6)
            ax.invert_yaxis()
            ax.set_xlabel("Msamples/s (median, min–max)   blue: PoCL CPU emulation, orange: native C")
            ax.set_title(f"lscem bench {tag}")
            fig.tight_layout()
            p = outdir / f"throughput-{tag}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            files.append(p)
        groups: dict[str, list] = {}
        for e in res:
            if e.get("group", "").startswith("scaling-"):
                groups.setdefault(e["group"], []).append(e)
        for g, es in groups.items():
            fig, ax = plt.subplots(figsize=(6, 4))
            series: dict[str, list] = {}
            for e in es:
                series.setdefault(e.get("series", e.get("kind")), []).append(e)
            for sname, se in series.items():
                xs = [e.get("x") for e in se]
                try:
                    order = sorted(range(len(se)), key=lambda i: float(xs[i]))
                    numeric = True
                except (TypeError, ValueError):
                    order = list(range(len(se)))
                    numeric = False
                se = [se[i] for i in order]
                x = [float(e["x"]) for e in se] if numeric else list(range(len(se)))
                y = [e["median"] for e in se]
                err = [[e["median"] - e["min"] for e in se], [e["max"] - e["median"] for e in se]]
                ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=sname)
                if not numeric:
                    ax.set_xticks(x, [str(e["x"]) for e in se])
            ax.set_xlabel(es[0].get("x_label", "parameter"))
            ax.set_ylabel("ms (median, min–max)")
            ax.set_title(f"{g} ({tag})")
            ax.legend(fontsize=7)
            fig.tight_layout()
            p = outdir / f"{g}-{tag}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            files.append(p)
    return files


# ------------------------------------------------------------------- compare
def compare_records(a: dict, b: dict) -> list[dict]:
    """Per benchmark present in both: ratio of medians B/A (time; >1: B slower) with
    noise bounds [min_B / max_A, max_B / min_A]; ``significant`` when the bounds
    exclude 1."""
    ia = {e["name"]: e for e in a.get("results", []) if e.get("median")}
    out = []
    for e in b.get("results", []):
        o = ia.get(e["name"])
        if o is None or not e.get("median"):
            continue
        r = e["median"] / o["median"]
        lo = e["min"] / o["max"] if o.get("max") else r
        hi = e["max"] / o["min"] if o.get("min") else r
        out.append({"name": e["name"], "a_median": o["median"], "b_median": e["median"],
                    "ratio": r, "low": lo, "high": hi, "speedup": 1 / r,
                    "significant": bool(lo > 1 or hi < 1), "unit": e.get("unit", "ms")})
    return out


def format_compare(rows: list[dict], a_name="A", b_name="B") -> str:
    lines = [f"| benchmark | {a_name} median ms | {b_name} median ms | B/A time ratio [bounds] | verdict |",
             "|---|---|---|---|---|"]
    for r in rows:
        verdict = ("B slower" if r["low"] > 1 else "B faster" if r["high"] < 1 else "within noise")
        lines.append(f"| {r['name']} | {_fmt(r['a_median'])} | {_fmt(r['b_median'])} | "
                     f"{r['ratio']:.3f} [{r['low']:.3f}, {r['high']:.3f}] | {verdict} |")
    if not rows:
        lines.append("| (no benchmark in common) | | | | |")
    return "\n".join(lines)
