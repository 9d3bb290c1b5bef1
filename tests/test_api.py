"""The Python API of docs/start.md ("The Python API"): names from ``bms_node``, imported on
first use."""

import subprocess
import sys

import numpy as np
import pytest

import bms_node
from bms_node import Recording, load_cell, make_estimator, resources, run
from bms_node.evaluation import run as run_module
from bms_node.model import cell as cell_module
from sim.scenario import make_recording


def test_names_are_the_modules_own():
    assert bms_node.load_cell is cell_module.load_cell
    assert bms_node.run is run_module.run and bms_node.Trace is run_module.Trace
    assert set(bms_node.__all__) >= {"load_cell", "make_estimator", "Recording", "run"}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = bms_node.nope


def test_import_bms_node_stays_light():
    code = "import sys, bms_node; print('numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out == "False\n"


def test_arrays_in_trace_out():
    drive = make_recording("udds", soc0=0.5, seed=1)
    n = 3000
    t, i, v = drive.time_s[:n], drive.current_a[:n], drive.voltage_v[:n]
    trace = run(make_estimator("ekf-dpr", load_cell(resources.cell_path()), soc0=0.5),
                Recording(time_s=t, current_a=i, voltage_v=v))
    assert len(trace.soc) == n and np.all(np.isfinite(trace.soc_std))
    assert abs(trace.soc[-1] - drive.soc_true[n - 1]) < 3 * trace.soc_std[-1]
