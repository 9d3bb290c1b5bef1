"""What tools/vcan-sandbox promises the command it runs: vcan0 up with a 1000-frame queue,
can-utils on PATH (the host's, or the ones it fetched into its cache), and inside the UML VM
the larger socket buffers and a way to load further modules without kmod."""

import os
import shutil
import sys
from pathlib import Path

import pytest

from bms_node import resources

pytestmark = pytest.mark.vcan
SETUP = resources.sandbox_path().with_name("vcan_setup.py")
ARPHRD_CAN = 280


def test_vcan0_is_a_can_link_up_with_a_1000_frame_queue(vcan_channel):
    link = Path("/sys/class/net") / vcan_channel
    assert int((link / "type").read_text()) == ARPHRD_CAN
    assert int((link / "flags").read_text(), 16) & 1  # IFF_UP
    assert int((link / "tx_queue_len").read_text()) == 1000


def test_can_utils_are_on_path(vcan_channel):
    for tool in ("candump", "cansend", "canplayer", "cangen"):
        assert shutil.which(tool), f"{tool} not on PATH ({os.environ['PATH']})"


@pytest.mark.skipif(os.environ.get("BMS_VCAN_SANDBOX") != "uml", reason="the UML VM only")
def test_in_the_vm_buffers_are_larger_and_modules_load_without_kmod(vcan_channel, run_process):
    rmem = int(os.environ.get("BMS_UML_RMEM_DEFAULT", 8388608))
    assert int(Path("/proc/sys/net/core/rmem_default").read_text()) == rmem
    run_process([sys.executable, str(SETUP), "load", "--root", os.environ["BMS_UML_MODROOT"],
                 "can-gw"])
    modules = Path("/proc/modules").read_text().split("\n")
    assert any(line.startswith("can_gw ") for line in modules)
    run_process([sys.executable, str(SETUP), "load", "--root", os.environ["BMS_UML_MODROOT"],
                 "can-gw"])  # loaded already: nothing to do
