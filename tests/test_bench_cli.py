"""``bms-node bench --quick``: the whole benchmark path in a few seconds."""

import json

from bms_node.cli import main


def test_quick_runs_every_measurement_but_the_full_run(capsys):
    assert main(["bench", "--quick", "--json", "--steps", "5000"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["steps"], result["repeats"], result["reference_steps"]) == (200, 1, 10)
    assert "full_run_s" not in result
    assert result["ekf_us_per_step"] > 0 and result["ekpf_us_per_step"] > 0
    assert result["loop_vs_vectorized_max_soc_diff"] < 1e-9
