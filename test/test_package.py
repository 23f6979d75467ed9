"""The package builds the ROS way: package.xml format 3, colcon build in a workspace."""
from __future__ import annotations

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from rosutil import ROOT


def test_package_xml_is_format_3_with_the_runtime_dependencies():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "passcoord_ros"
    deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "std_msgs", "diagnostic_msgs", "rcl_interfaces", "launch_ros"} <= deps
    tests = {e.text for e in root.findall("test_depend")}
    assert {"python3-pytest", "python3-pytest-timeout", "ament_flake8", "ament_pep257"} <= tests
    assert root.find("export/build_type").text == "ament_python"
    assert (ROOT / "resource" / "passcoord_ros").is_file()


def test_colcon_build_installs_nodes_config_and_the_index_marker(tmp_path):
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        colcon = shutil.which("colcon")
    assert colcon, "colcon is in requirements-dev.txt"
    src = tmp_path / "ws" / "src" / "passcoord_ros"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "install", "log",
                                                             "__pycache__", "*.egg-info"))
    res = subprocess.run([str(colcon), "build", "--packages-select", "passcoord_ros"], cwd=tmp_path / "ws",
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    inst = tmp_path / "ws" / "install" / "passcoord_ros"
    for exe in ("agent_node", "monitor_node", "passcoord"):
        assert (inst / "lib" / "passcoord_ros" / exe).is_file()       # where `ros2 run` looks
    share = inst / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "passcoord_ros").is_file()
    assert (share / "passcoord_ros" / "package.xml").is_file()
    assert (share / "passcoord_ros" / "config" / "inventory.yaml").is_file()
    assert (share / "passcoord_ros" / "config" / "graphs" / "fig1.yaml").is_file()
    assert (share / "passcoord_ros" / "launch" / "network.launch.py").is_file()   # where ros2 launch looks
