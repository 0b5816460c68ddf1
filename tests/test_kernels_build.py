"""Every .cl file builds with every preset and every mode, type and layout, warning-free.

pyopencl turns a non-empty build log into a CompilerWarning, which the pytest
configuration makes an error: a vendor attribute that leaks into the PoCL build fails
here.  The #error guards of params.h are checked to fire."""

from __future__ import annotations

import pyopencl as cl
import pytest

from lscem import params
from lscem.runtime import kernel_dir

CL_FILES = sorted(p.name for p in kernel_dir().glob("*.cl"))


def _build(runtime, name, values):
    kd = kernel_dir()
    src = (kd / name).read_text()
    opts = params.build_options(values) + ["-I", str(kd / "include")]
    return cl.Program(runtime.context, src).build(options=opts)


def test_kernel_files_found():
    assert "raycast_ndrange.cl" in CL_FILES and "raycast_pipeline.cl" in CL_FILES


@pytest.mark.parametrize("preset", [p for p in params.PRESETS])
@pytest.mark.parametrize("name", CL_FILES)
def test_every_file_builds_with_every_preset(runtime, name, preset):
    for layout in params.LAYOUTS:
        values = params.resolve(preset, LAYOUT=layout, MODE="alpha")
        prg = _build(runtime, name, values)
        assert prg.get_info(cl.program_info.KERNEL_NAMES)


@pytest.mark.parametrize("name", CL_FILES)
def test_every_file_builds_for_every_mode_type_and_layout(runtime, name):
    for mode in params.MODES:
        for vt in params.VOXEL_TYPES:
            for layout in params.LAYOUTS:
                values = params.resolve(MODE=mode, VOXEL_TYPE=vt, LAYOUT=layout)
                prg = _build(runtime, name, values)
                assert prg.get_info(cl.program_info.KERNEL_NAMES)


@pytest.mark.parametrize("name", CL_FILES)
def test_kernels_start_with_an_essay(name):
    text = (kernel_dir() / name).read_text()
    head = text.split("*/", 1)[0]
    assert head.lstrip().startswith("/*") and "-D parameters" in head and len(head) > 600


@pytest.mark.parametrize("drop,message", [
    ("BRICK", "BRICK"), ("TF_SIZE", "TF_SIZE"), ("NUM_CU", "NUM_CU"),
    ("MODE", "MODE_"), ("VOXEL_TYPE", "VOXEL_TYPE_"),
])
def test_missing_parameter_fails_with_its_name(runtime, drop, message):
    values = params.resolve()
    opts = [o for o in params.build_options(values) if not o.startswith(f"-D{drop}")]
    kd = kernel_dir()
    src = (kd / "raycast_ndrange.cl").read_text()
    with pytest.raises(cl.RuntimeError, match=message):
        cl.Program(runtime.context, src).build(options=opts + ["-I", str(kd / "include")])


def test_bad_parameter_value_fails_in_kernel_too(runtime):
    kd = kernel_dir()
    src = (kd / "raycast_ndrange.cl").read_text()
    opts = [o if not o.startswith("-DBRICK=") else "-DBRICK=3"
            for o in params.build_options(params.resolve())]
    with pytest.raises(cl.RuntimeError, match="BRICK must be a power of two"):
        cl.Program(runtime.context, src).build(options=opts + ["-I", str(kd / "include")])


def test_python_table_rejects_bad_values():
    with pytest.raises(params.ParamError, match="BRICK=3"):
        params.resolve(BRICK=3)
    with pytest.raises(params.ParamError, match="unknown build parameter"):
        params.resolve(FOO=1)
    with pytest.raises(params.ParamError, match="unknown preset"):
        params.resolve("nope")


def test_markdown_table_lists_every_parameter():
    table = params.markdown_table()
    for name in params.PARAMS:
        assert f"`{name}`" in table


def test_parameters_doc_is_current():
    from pathlib import Path

    doc = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"
    assert doc.read_text() == params.parameters_doc(), \
        "docs/parameters.md is stale: lscem params > docs/parameters.md"
