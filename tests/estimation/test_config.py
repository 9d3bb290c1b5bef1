"""Estimator configuration files: the shipped ones load, bad ones fail naming file and key."""

from __future__ import annotations

import copy

import pytest
import yaml

from bms_node.estimation import EstimatorConfigError, available_configs, load_config
from bms_node.estimation.config import resolve_config_path


def test_shipped_configurations_load():
    assert {"ekf-thevenin", "ekf-dpr", "ekpf-dpr"} <= set(available_configs())
    ekpf = load_config("ekpf-dpr")
    assert ekpf.filter == "ekpf" and ekpf.model == "dpr" and ekpf.particles.count == 200
    assert load_config("ekf-thevenin").model == "thevenin"
    assert load_config("ekf-dpr").particles is None
    for name in ("ekf-thevenin", "ekf-dpr", "ekpf-dpr"):  # the daemon checks rests with each
        assert load_config(name).rest is not None


def base() -> dict:
    return yaml.safe_load(resolve_config_path("ekpf-dpr").read_text())


CASES = [
    (lambda d: d.pop("measurement_noise"), "'measurement_noise': missing"),
    (lambda d: d["initial"].pop("soc"), "'initial.soc': missing"),
    (lambda d: d["process_noise"].update(soc_var=1), "'process_noise.soc_var': unknown key"),
    (lambda d: d.update(filter="ukf"), "'filter': expected one of ekf, ekpf"),
    (lambda d: d.update(model="rc2"), "'model': expected one of dpr, thevenin"),
    (lambda d: d["initial"].update(soc=1.5), "'initial.soc': 1.5 outside"),
    (lambda d: d["initial"].update(soc_std=0), "'initial.soc_std': 0.0 outside"),
    (lambda d: d["measurement_noise"].update(voltage_std_v="5 mV"),
     "'measurement_noise.voltage_std_v': expected a number"),
    (lambda d: d["process_noise"].update(up_var_v2_per_s=-1e-6),
     "'process_noise.up_var_v2_per_s': -1e-06 outside"),
    (lambda d: d["particles"].update(count=0), "'particles.count': expected an integer >= 1"),
    (lambda d: d["particles"].update(count=2.5), "'particles.count': expected an integer"),
    (lambda d: d["particles"].update(weighting="full"), "'particles.weighting': removed"),
    (lambda d: d["particles"].update(proposal_scale=0.0), "'particles.proposal_scale': removed"),
    (lambda d: d["particles"].update(resample_threshold=2), "'particles.resample_threshold'"),
    (lambda d: d.pop("particles"), "'particles': missing (required for filter: ekpf)"),
    (lambda d: d.update(filter="ekf"), "'particles': only allowed with filter: ekpf"),
    (lambda d: d.update(seed=-1), "'seed': expected an integer >= 0"),
    (lambda d: d.update(format_version=3), "'format_version': expected 1"),
    (lambda d: d["rest_check"].update(current_c=0.0), "'rest_check.current_c': 0.0 outside"),
    (lambda d: d["rest_check"].update(check_s=float("nan")), "'rest_check.check_s': nan"),
    (lambda d: d["rest_check"].update(check_s=5.0), "'rest_check.check_s': 5.0 outside"),
    (lambda d: d["rest_check"].update(voltage_tolerance_v=-0.01),
     "'rest_check.voltage_tolerance_v': -0.01 outside"),
    (lambda d: d["rest_check"].update(sigmas=0.5), "'rest_check.sigmas': 0.5 outside"),
    (lambda d: d["rest_check"].update(relaxation_tau_s=float("inf")),
     "'rest_check.relaxation_tau_s': inf outside"),
    (lambda d: d["rest_check"].update(seconds=30), "'rest_check.seconds': unknown key"),
    (lambda d: d["rest_check"].pop("sigmas"), "'rest_check.sigmas': missing"),
    (lambda d: d["rest_check"].update(hysteresis_soc=0.6),
     "'rest_check.hysteresis_soc': 0.6 outside"),
    (lambda d: d["rest_check"].update(hysteresis_soc=float("nan")),
     "'rest_check.hysteresis_soc': nan"),
]


def test_the_hysteresis_side_is_optional_and_off_when_absent(tmp_path):
    """Shipped: 0.05 (the side follows the current); a file without the key (as before it
    existed) loads with 0, the side never taken as known."""
    assert load_config("ekpf-dpr").rest.hysteresis_soc == 0.05
    data = copy.deepcopy(base())
    del data["rest_check"]["hysteresis_soc"]
    path = tmp_path / "older.yaml"
    path.write_text(yaml.safe_dump(data))
    assert load_config(path).rest.hysteresis_soc == 0.0


@pytest.mark.parametrize(("edit", "message"), CASES)
def test_errors_name_file_and_key(tmp_path, edit, message):
    data = copy.deepcopy(base())
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(EstimatorConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: key "), str(info.value)
    assert message in str(info.value)


def test_unknown_name_lists_known_ones():
    with pytest.raises(EstimatorConfigError, match=r"known names: .*ekpf-dpr"):
        load_config("ekpf-nope")
