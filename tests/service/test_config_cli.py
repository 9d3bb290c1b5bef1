"""``bms-node config``: says which node.yaml ``run`` reads; writes the default to edit."""

from bms_node import resources
from bms_node.cli import main
from bms_node.service import config
from bms_node.service.config import load_config


def test_prints_the_file_run_would_read(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(config, "SYSTEM_CONFIG", tmp_path / "absent.yaml")
    monkeypatch.delenv("BMS_NODE_CONFIG", raising=False)
    assert main(["config"]) == 0
    assert capsys.readouterr().out == f"{resources.node_yaml_path()} (shipped default)\n"
    monkeypatch.setenv("BMS_NODE_CONFIG", str(tmp_path / "mine.yaml"))
    assert main(["config"]) == 0
    assert capsys.readouterr().out == f"{tmp_path / 'mine.yaml'} ($BMS_NODE_CONFIG)\n"


def test_write_refuses_to_overwrite_without_force(tmp_path, capsys):
    target = tmp_path / "node.yaml"
    assert main(["config", "--write", str(target)]) == 0
    assert target.read_bytes() == resources.node_yaml_path().read_bytes()
    assert load_config(target).cell == resources.cell_path()  # loads where it was written
    target.write_text("mine\n")
    assert main(["config", "--write", str(target)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"bms-node config: --write {target}: exists (--force replaces it)"]
    assert target.read_text() == "mine\n"
    assert main(["config", "--write", str(target), "--force"]) == 0
    assert target.read_bytes() == resources.node_yaml_path().read_bytes()


def test_write_into_a_missing_directory_is_one_line(tmp_path, capsys):
    assert main(["config", "--write", str(tmp_path / "no" / "node.yaml")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"bms-node config: --write {tmp_path / 'no' / 'node.yaml'}: directory "
        f"{tmp_path / 'no'} does not exist"]


def test_path_names_each_shipped_file(capsys):
    for name, path in (("dbc", resources.dbc_path()), ("unit", resources.unit_file_path()),
                       ("vcan-sandbox", resources.sandbox_path())):
        assert main(["config", "--path", name]) == 0
        assert capsys.readouterr().out == f"{path}\n"
