"""`up --devices netns`: every device in a network namespace of its own, on a bridge, with
a router of its own; the same numbers as `run`; partitions that heal; nothing left
behind after the end, a bad shaping string, or the run killed."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from services import devices
from services.devices import DeviceError, DeviceNetwork, left_behind

WHY_NOT = devices.unavailable()
needs_root = pytest.mark.skipif(WHY_NOT is not None, reason=f"--devices netns: {WHY_NOT}")


def ommatidia(*args, **kw):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=600, **kw)


def prefix_of(stderr: str) -> str:
    found = re.search(r"network namespace (om[0-9a-f]{4})-<name>", stderr)
    assert found, stderr[-2000:]
    return found.group(1)


def test_without_root_it_is_one_clear_line(monkeypatch):
    monkeypatch.setattr(devices.os, "geteuid", lambda: 1000)
    with pytest.raises(DeviceError, match="needs root"):
        DeviceNetwork(["cam1"])


def test_netem_and_cut_need_devices_netns():
    done = ommatidia("up", "street-sparse", "--frames", "2", "--netem", "netem delay 5ms")
    assert done.returncode == 2 and "give that too" in done.stderr
    bad = ommatidia("up", "street-sparse", "--devices", "netns", "--cut", "cam1@x")
    assert bad.returncode == 2 and "expected DEVICE@START+SECONDS" in bad.stderr


@needs_root
def test_every_device_in_its_own_namespace_gives_runs_numbers_and_leaves_nothing(tmp_path):
    logs = tmp_path / "logs"
    netns = ommatidia("up", "street-sparse", "--frames", "30", "--seed", "1", "--devices",
                      "netns", "--json", str(tmp_path / "netns.json"), "--logs", str(logs))
    assert netns.returncode == 0, netns.stderr[-3000:]
    prefix = prefix_of(netns.stderr)
    assert left_behind(prefix) == []
    # each camera joined its own router, at its own address, not the host's loopback
    routers = {p.stem for p in logs.glob("router-*.log")}
    assert routers == {"router-evaluator", "router-sim", "router-cam1", "router-cam2",
                       "router-cam3"}
    local = ommatidia("run", "street-sparse", "--frames", "30", "--seed", "1", "--quiet",
                      "--plot", "none", "--json", str(tmp_path / "run.json"))
    assert local.returncode == 0, local.stderr
    assert (json.loads((tmp_path / "netns.json").read_text())["tracking"]
            == json.loads((tmp_path / "run.json").read_text())["tracking"])


@needs_root
def test_a_shaping_string_tc_refuses_is_one_line_and_nothing_is_left():
    before = set(left_behind("om"))
    done = ommatidia("up", "street-sparse", "--frames", "5", "--devices", "netns",
                     "--netem", "bogus 42")
    assert done.returncode == 2, done.stderr[-2000:]
    assert "--netem 'bogus 42': tc refused it" in done.stderr
    assert "Traceback" not in done.stderr
    assert set(left_behind("om")) == before


@needs_root
def test_a_camera_cut_off_for_a_while_comes_back_and_nothing_is_lost(tmp_path):
    logs = tmp_path / "logs"
    flags = ["street-sparse", "--frames", "200", "--seed", "2"]
    log = tmp_path / "cut.mcap"
    cut = ommatidia("up", *flags, "--devices", "netns", "--cut", "cam2@3+6", "--json",
                    str(tmp_path / "cut.json"), "--logs", str(logs), "--record", str(log))
    assert cut.returncode == 0, cut.stderr[-3000:]
    # the recorder, a device of its own, lost nothing: its recording scores the same
    again = ommatidia("replay-log", str(log), "--json", str(tmp_path / "again.json"))
    assert again.returncode == 0, again.stderr[-2000:]
    assert (json.loads((tmp_path / "again.json").read_text())["tracking"]
            == json.loads((tmp_path / "cut.json").read_text())["tracking"])
    assert "up: cam2 cut off" in cut.stderr and "up: cam2 back" in cut.stderr
    assert left_behind(prefix_of(cut.stderr)) == []
    whole = ommatidia("run", *flags, "--quiet", "--plot", "none", "--json",
                      str(tmp_path / "run.json"))
    assert whole.returncode == 0, whole.stderr
    a = json.loads((tmp_path / "cut.json").read_text())["tracking"]
    b = json.loads((tmp_path / "run.json").read_text())["tracking"]
    assert a["ground_plane"]["num_frames"] == 200 and not json.loads(
        (tmp_path / "cut.json").read_text())["interrupted"]
    for key in ("mota", "idf1"):
        assert abs(a["ground_plane"][key] - b["ground_plane"][key]) <= 2.0, (a, b)


@needs_root
def test_killing_up_leaves_nothing_behind(tmp_path):
    with (tmp_path / "up.err").open("w") as err:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-sparse",
                               "--frames", "2000", "--devices", "netns"], stderr=err)
    give_up, prefix = time.monotonic() + 120, None
    while prefix is None and time.monotonic() < give_up:
        found = re.search(r"namespace (om[0-9a-f]{4})-", (tmp_path / "up.err").read_text())
        prefix = found.group(1) if found else None
        time.sleep(0.2)
    assert prefix and up.poll() is None
    while time.monotonic() < give_up and "router on" not in (tmp_path / "up.err").read_text():
        time.sleep(0.2)
    spaces = [n for n in left_behind(prefix) if n.startswith(f"{prefix}-")]
    inside = [int(pid) for n in spaces for pid in subprocess.run(
        ["ip", "netns", "pids", n], capture_output=True, text=True).stdout.split()]
    assert spaces and inside  # the namespaces are there, and the run's processes in them
    up.send_signal(signal.SIGKILL)  # no clean-up of its own: the watchdog's
    up.wait(10)
    while left_behind(prefix) and time.monotonic() < give_up:
        time.sleep(0.2)
    assert left_behind(prefix) == []
    time.sleep(0.5)
    assert [pid for pid in inside if _alive(pid)] == []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie of a process already gone counts as gone
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().split()[2] != "Z"


@needs_root
def test_a_devices_router_killed_mid_run_is_restarted_and_the_run_completes(tmp_path):
    with (tmp_path / "up.err").open("w") as err:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "street-sparse",
                               "--frames", "300", "--seed", "3", "--devices", "netns",
                               "--restart", "--json", str(tmp_path / "up.json")], stderr=err)
    said = tmp_path / "up.err"
    give_up = time.monotonic() + 120
    while time.monotonic() < give_up and "frames" not in said.read_text():
        time.sleep(0.2)  # the sequence has started
    prefix = prefix_of(said.read_text())
    pids = subprocess.run(["ip", "netns", "pids", f"{prefix}-cam2"], capture_output=True,
                          text=True).stdout.split()
    router = [p for p in pids if "router" in open(f"/proc/{p}/cmdline").read()]
    assert len(router) == 1
    os.kill(int(router[0]), signal.SIGKILL)
    assert up.wait(300) == 0, said.read_text()[-3000:]
    assert "router-cam2 exited with code" in said.read_text()
    assert "restarting it" in said.read_text()
    assert left_behind(prefix) == []
    local = ommatidia("run", "street-sparse", "--frames", "300", "--seed", "3", "--quiet",
                      "--plot", "none", "--json", str(tmp_path / "run.json"))
    a = json.loads((tmp_path / "up.json").read_text())["tracking"]["ground_plane"]
    b = json.loads((tmp_path / "run.json").read_text())["tracking"]["ground_plane"]
    assert a["num_frames"] == 300
    assert abs(a["mota"] - b["mota"]) <= 2.0 and abs(a["idf1"] - b["idf1"]) <= 2.0, (a, b)


@needs_root
def test_a_drone_in_its_own_namespace_flies_over_mavlink_across_the_bridge(tmp_path):
    done = ommatidia("up", "street-sparse", "--frames", "16", "--drones", "1", "--devices",
                     "netns", "--json", str(tmp_path / "up.json"), "--logs",
                     str(tmp_path / "logs"))
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((tmp_path / "up.json").read_text())["drones"]["frames_reported"][
        "drone1"] == 16
    # it dialled the simulator's autopilot at the simulator's device address
    sim_address = re.search(r"autopilot on tcp:(10\.213\.\d+\.\d+):\d+",
                            (tmp_path / "logs" / "drone1.log").read_text())
    assert sim_address and not sim_address.group(1).startswith("127.")
    assert left_behind(prefix_of(done.stderr)) == []
