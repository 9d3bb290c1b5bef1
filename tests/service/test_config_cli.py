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


def test_write_never_goes_through_a_link_or_into_a_fifo(tmp_path, capsys):
    """Issue 23: ``--write LINK --force`` wrote through the link, ``--write FIFO`` hung."""
    import os

    keep = tmp_path / "keep.txt"
    keep.write_text("keep me\n")
    link = tmp_path / "link.yaml"
    link.symlink_to(keep)
    assert main(["config", "--write", str(link), "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--write {link} is a symbolic link" in err[0], err
    assert keep.read_text() == "keep me\n" and link.is_symlink()
    dangling = tmp_path / "dangling.yaml"
    dangling.symlink_to(tmp_path / "nowhere.yaml")
    assert main(["config", "--write", str(dangling)]) == 2
    assert not (tmp_path / "nowhere.yaml").exists()
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    assert main(["config", "--write", str(fifo), "--force"]) == 2  # at once, no reader
    assert "is a FIFO" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*.tmp"))


def test_force_replaces_the_file_with_the_default_readable_by_others(tmp_path):
    import os
    import stat

    target = tmp_path / "node.yaml"
    target.write_text("mine\n")
    hard = tmp_path / "hardlink.yaml"
    os.link(target, hard)
    old = os.umask(0o022)
    try:
        assert main(["config", "--write", str(target), "--force"]) == 0
    finally:
        os.umask(old)
    assert target.read_bytes() == resources.node_yaml_path().read_bytes()
    assert hard.read_text() == "mine\n"  # replaced, not written into
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # the daemon's user reads it
