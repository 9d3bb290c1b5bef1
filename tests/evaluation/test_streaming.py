"""Evaluation piece by piece: the same figures to the bit as over the whole run, and a trace
CSV identical to the one written from whole traces."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node import resources
from bms_node.evaluation import metrics
from bms_node.evaluation.evaluate import evaluate, evaluate_pieces, to_json
from bms_node.evaluation.inputs import open_recording
from bms_node.model import load_cell
from bms_node.recording import RecordingError, iter_csv, read_csv, write_csv
from sim.scenario import make_recording


def error_walk(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times (s, irregular), an estimate wandering in and out of a 2 % band around a
    truth, and a σ."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.05, 0.3, n))
    truth = rng.uniform(0.2, 0.8, n)
    error = np.cumsum(rng.normal(0, 0.002, n)) * np.exp(-np.arange(n) / (n / 3))
    return t, truth + error, truth, rng.uniform(0.001, 0.03, n)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("piece", [1, 7, 500, 4096])
def test_scorer_over_pieces_equals_compute_to_the_bit(seed, piece):
    t, est, truth, std = error_walk(9000, seed)
    for hold in (0.0, 30.0, 300.0):
        whole = metrics.compute(t, est, truth, std, 2.0, hold)
        scorer = metrics.Scorer(2.0, hold)
        for a in range(0, len(t), piece):
            scorer.add(t[a:a + piece], est[a:a + piece], truth[a:a + piece], std[a:a + piece])
        assert scorer.result() == whole, (seed, piece, hold)


def test_scorer_that_never_converges():
    t = np.arange(100.0)
    scorer = metrics.Scorer(2.0, 10.0)
    scorer.add(t, np.full(100, 0.9), np.full(100, 0.5), np.full(100, 0.01))
    assert scorer.result() == metrics.compute(t, np.full(100, 0.9), np.full(100, 0.5),
                                              np.full(100, 0.01), 2.0, 10.0)
    assert scorer.result().convergence_s is None


def test_iter_csv_pieces_make_the_file(tmp_path):
    rec = make_recording("us06", soc0=0.6, seed=2).slice(0, 3000)
    write_csv(rec, tmp_path / "r.csv")
    whole = read_csv(tmp_path / "r.csv")
    pieces = list(iter_csv(tmp_path / "r.csv", piece_rows=700))
    assert [len(p) for p in pieces] == [700, 700, 700, 700, 200]
    for name in ("time_s", "current_a", "voltage_v", "soc_true"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in pieces]),
                                      getattr(whole, name))


def test_iter_csv_names_rows_of_the_whole_file(tmp_path):
    rows = ["time_s,current_a,voltage_v"] + [f"{0.1 * k:.1f},1.0,3.3" for k in range(50)]
    rows[31] = "2.5,1.0,3.3"  # row 32: back in time, in the 5th piece of 7 rows
    (tmp_path / "r.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match=r"not strictly increasing at row 32 \(2.5 s "
                                             r"after 2.9 s\)"):
        list(iter_csv(tmp_path / "r.csv", piece_rows=7))
    rows[31] = "3.0,1.0,3.3_0"
    (tmp_path / "r.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match="row 32, column 'voltage_v': not a number"):
        list(iter_csv(tmp_path / "r.csv", piece_rows=7))


def test_streamed_file_scores_as_the_whole_recording(tmp_path, monkeypatch):
    rec = make_recording("udds", soc0=0.7, seed=4).slice(0, 2500)
    write_csv(rec, tmp_path / "r.csv")
    cell = load_cell(resources.cell_path())
    configs = ["ekf-thevenin", "ekpf-dpr"]
    whole = evaluate(configs, cell, read_csv(tmp_path / "r.csv"), 0.5, seed=1, hold_s=60)
    monkeypatch.setattr("bms_node.recording.CHUNK_ROWS", 300)
    pieces = open_recording(tmp_path / "r.csv")
    assert len(list(pieces)) == 9  # really in pieces
    streamed = evaluate_pieces(configs, cell, lambda: iter(pieces), 0.5, seed=1, hold_s=60)
    strip = [{k: v for k, v in r.items() if k != "elapsed_s"} for r in to_json(whole)]
    assert [{k: v for k, v in r.items() if k != "elapsed_s"}
            for r in to_json(streamed)] == strip
    assert all(r.trace is None for r in streamed)
