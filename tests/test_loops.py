"""The per-loop table (kernels/raycast_pipeline.loops.json) agrees with the kernel.

* Every labelled loop of raycast_pipeline.cl (a loop whose line ends in ``/* LABEL */``)
  has a row, and every row a loop.
* The kernel asks for II 1 exactly where the table claims it: the Intel build of every
  mode and march is run through clang's preprocessor, and the line before each labelled
  loop must be ``#pragma ii 1`` when the table's II is 1 and must not be otherwise (a
  float recurrence at II 1 is what aoc refuses or pays for in fMAX).  The same for the
  Vitis build's ``xcl_pipeline_loop(1)``.
* docs/fpga.md carries the table as rendered by ``bench.model.loops_table``.

Skips the preprocessor checks where clang is absent."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from lscem import params
from lscem.bench import model
from lscem.runtime import kernel_dir

CLANG = shutil.which("clang")
LABEL = re.compile(r"^\s*(for|while|FOR_CU_SHARE)\b.*/\*\s*([A-Z_]+)\s*\*/\s*$")


def _labels(text: str) -> list[str]:
    return [m.group(2) for line in text.splitlines() if (m := LABEL.match(line))]


def test_every_labelled_loop_has_a_row():
    src = (kernel_dir() / "raycast_pipeline.cl").read_text()
    labels = _labels(src)
    rows = [r["label"] for r in model.loops()["loops"]]
    assert sorted(set(labels)) == sorted(rows)
    kernels = {r["label"]: r["kernel"] for r in model.loops()["loops"]}
    for label, kernel in kernels.items():
        body = src[src.index(f"void {kernel}_body"):]
        body = body[:body.index("STAGE_KERNELS")]
        assert f"/* {label} */" in body, (label, kernel)
    assert set(model.loops()["per_sample_loops"]) <= set(rows)


def _preprocess(target: str, values: dict) -> str:
    kd = kernel_dir()
    cmd = [CLANG, "-E", "-C", "-cl-std=CL2.0", "-Xclang", "-finclude-default-header",
           f"-D{target}", *params.build_options(values), "-I", str(kd / "include"),
           str(kd / "raycast_pipeline.cl")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout


@pytest.mark.skipif(CLANG is None, reason="clang not installed (apt-get install clang)")
@pytest.mark.parametrize("target,pragma,preset", [
    ("INTEL_FPGA", re.compile(r"^\s*#pragma ii 1\s*$"), "stratix10"),
    ("XILINX_FPGA", re.compile(r"xcl_pipeline_loop\(1\)"), "alveo-u280"),
])
@pytest.mark.parametrize("march", params.MARCHES)
@pytest.mark.parametrize("mode", params.MODES)
def test_ii_1_is_requested_exactly_where_the_table_claims_it(target, pragma, preset, mode, march):
    out = _preprocess(target, params.resolve(preset, MODE=mode, MARCH=march))
    lines = [ln for ln in out.splitlines() if ln.strip()]
    seen = set()
    for i, line in enumerate(lines):
        m = LABEL.match(line)
        if not m:
            continue
        label = m.group(2)
        seen.add(label)
        claims = model.loop_ii(label, mode=mode, march=march) == 1
        asks = bool(pragma.search(lines[i - 1]))
        assert asks == claims, f"{label} ({mode}, {march}): kernel asks II 1: {asks}, table: {claims}"
    assert seen == {r["label"] for r in model.loops()["loops"]}


def test_docs_carry_the_current_table():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "fpga.md").read_text()
    block = doc.split("<!-- loops:begin -->", 1)[1].split("<!-- loops:end -->", 1)[0]
    assert block.strip() == model.loops_table().strip(), \
        "docs/fpga.md's loop table is stale: paste lscem.bench.model.loops_table()"
