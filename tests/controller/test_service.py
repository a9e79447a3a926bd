"""`reachsteer run`: config validation, refusal to start, logging, and the service as a real
process (signals, sd_notify, the final inactive frame)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import structlog

from tools import cli
from controller.can.codec import CanCodec
from controller.config import ConfigError, load_config, parse_config
from controller.logs import EventLog, RateLimiter
from controller.loop import REQUIRED_INPUTS
from controller.models import load_models
from controller.safety import Mode
from tests.controller import onnx_models as om
from tests.controller.vehicle import Rig

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "deploy" / "controller.toml"


@pytest.fixture(autouse=True)
def _restore_structlog():
    yield
    structlog.reset_defaults()  # `reachsteer run` configures logging globally


def test_the_example_config_is_valid_and_its_filters_pass_every_input() -> None:
    cfg = load_config(EXAMPLE)
    assert cfg.bus.interface == "socketcan" and cfg.bus.channel == "can0"
    codec = CanCodec(cfg.dbc)
    filters = cfg.bus.kwargs()["can_filters"]
    for name in REQUIRED_INPUTS + tuple(codec.spec(n).name for n in codec.tx_names):
        fid = codec.spec(name).frame_id
        assert any(fid & f["can_mask"] == f["can_id"] & f["can_mask"] for f in filters), name
    assert cfg.realtime.sched_fifo_priority == 80 and cfg.realtime.mlockall


@pytest.mark.parametrize(
    ("toml", "field"),
    [
        ('[bus]\ninterface = "virtual"\n[loop]\nperiod_s = -1\n', "loop.period_s"),
        ('[bus]\ninterface = "virtual"\n[models]\naction_source = "magic"\n', "models.action_source"),
        ('[bus]\ninterface = "virtual"\n[safety.limits]\nmax_angle_rad = 3.0\n', "safety.limits.max_angle_rad"),
        ('[bus]\ninterface = "virtual"\n[authority]\ngamma_min = "high"\n', "authority.gamma_min"),
        ('[bus]\ninterface = "virtual"\n[loop]\nperiod = 0.01\n', "loop.period"),
        ('[bus]\nchannel = "can0"\n', "bus.interface"),
        # software filters stall the drain (python-can's recv(timeout=0) gives None on a filtered frame)
        ('[bus]\ninterface = "virtual"\ncan_filters = [{can_id = 0x110, can_mask = 0x7FF}]\n', "bus.can_filters"),
        ('[loop]\nperiod_s = 0.01\n', "bus"),
        ('bus = "can0"\n', "bus"),
        ("[bus\n", "(file)"),
    ],
)
def test_config_errors_name_the_field(tmp_path: Path, toml: str, field: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert e.value.field == field and str(path) in str(e.value)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="missing"):
        load_config(tmp_path / "nope.toml")


def _write_config(tmp_path: Path, models_dir: Path, channel: str, extra: str = "") -> Path:
    path = tmp_path / "controller.toml"
    path.write_text(textwrap.dedent(f"""\
        [bus]
        interface = "virtual"
        channel = "{channel}"
        [models]
        dir = "{models_dir}"
        [safety.modes]
        recovery_ticks = 5
        """) + extra)
    return path


def test_check_accepts_a_good_setup(tmp_path: Path, capsys) -> None:
    d = om.write_default_models(tmp_path / "models")
    assert cli.main(["run", "--config", str(_write_config(tmp_path, d, "check")), "--check"]) == 0
    out = capsys.readouterr().out
    record = json.loads(out.strip().splitlines()[-1])
    assert record["event"] == "check_ok" and set(record["models"]) == {"vh", "qh", "policy"}


def test_a_bad_model_refuses_the_start_naming_file_and_field(tmp_path: Path, capsys) -> None:
    d = om.write_default_models(tmp_path / "models")
    (d / "qh.onnx").write_bytes((d / "qh.onnx").read_bytes() + b"\0")
    assert cli.main(["run", "--config", str(_write_config(tmp_path, d, "refuse"))]) == 78
    err = capsys.readouterr().err
    assert "qh.onnx" in err and "qh.sha256" in err and "refusing to start" in err


def test_an_envelope_wider_than_the_dbc_refuses_the_start(tmp_path: Path, capsys) -> None:
    d = om.write_default_models(tmp_path / "models")
    cfg = _write_config(tmp_path, d, "wide", "[safety.limits]\nmax_angle_rad = 0.9\n")
    assert cli.main(["run", "--config", str(cfg), "--check"]) == 78
    assert "delta_f_cmd_rad" in capsys.readouterr().err


def test_a_bad_config_exits_with_ex_config(tmp_path: Path, capsys) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[bus]\ninterface = "virtual"\n[loop]\nperiod_s = 1.0\n')
    assert cli.main(["run", "--config", str(path)]) == 78
    assert "loop.period_s" in capsys.readouterr().err


def test_an_unopenable_bus_exits_with_ex_unavailable(tmp_path: Path, capsys) -> None:
    d = om.write_default_models(tmp_path / "models")
    path = tmp_path / "c.toml"
    path.write_text(f'[bus]\ninterface = "no_such_interface"\n[models]\ndir = "{d}"\n')
    assert cli.main(["run", "--config", str(path)]) == 69
    assert "cannot open the bus" in capsys.readouterr().err


class _Capture:
    def __init__(self) -> None:
        self.records: list[tuple[str, str, dict]] = []

    def __getattr__(self, level: str):
        return lambda event, **kw: self.records.append((level, event, kw))


def test_rate_limiter() -> None:
    r = RateLimiter(1.0)
    assert r.allow("a", 0.0) == 0 and r.allow("a", 0.5) is None and r.allow("a", 0.9) is None
    assert r.allow("b", 0.9) == 0  # keys are independent
    assert r.allow("a", 1.0) == 2  # and the suppressed count is reported


def test_event_log_writes_only_on_flush_and_survives_a_broken_sink() -> None:
    class Broken:
        def warning(self, *a, **k):
            raise OSError("stdout closed")

    cap = _Capture()
    log = EventLog(cap, 1.0)
    log.add("warning", "fault", 0.0, faults=["X"])
    assert cap.records == []
    log.flush()
    assert cap.records == [("warning", "fault", {"faults": ["X"]})]
    broken = EventLog(Broken(), 1.0)
    broken.add("warning", "fault", 0.0)
    broken.flush()  # no raise


def test_faults_and_mode_changes_are_logged_rate_limited_without_per_tick_records(tmp_path: Path) -> None:
    cap = _Capture()
    models = load_models(om.write_default_models(tmp_path), require_policy=True)
    cfg = parse_config({"bus": {"interface": "virtual"}, "safety": {"modes": {"recovery_ticks": 5}},
                        "authority": om.PAPER_AUTHORITY})  # the fixture networks' scale
    rig = Rig(models, cfg, logger=cap)
    try:
        rig.run(20)
        rig.ctl.events.flush()
        events = [e for _, e, _ in cap.records]
        assert events.count("mode_change") == 1 and cap.records[0][2]["to"] == "ACTIVE"
        # a flapping input: 300 ticks (3 s) of alternating silence and recovery
        cap.records.clear()
        for k in range(300):
            rig.vehicle.silent = {"INS_Motion"} if (k // 10) % 2 else set()
            rig.tick()
            rig.ctl.events.flush()
        faults = [kw for _, e, kw in cap.records if e == "fault"]
        assert 1 <= len(faults) <= 4  # one per kind per second of injected time
        assert "INS_Motion" in faults[0]["inputs"]
        assert len(cap.records) < 30  # nothing per tick
    finally:
        rig.close()


# -- the service as a process -------------------------------------------------------------

_CHILD = r"""
import json, pathlib, sys, threading, can
from controller.can import CanCodec
from tools import cli
channel, out, ticked, ticks = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[4]), int(sys.argv[5])
command_id = CanCodec().spec("REACHSTEER_Command").frame_id
listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
frames, done = [], threading.Event()
def pump():
    commands = 0
    while not done.is_set():
        m = listener.recv(0.02)
        if m is not None:
            frames.append([m.arbitration_id, m.is_extended_id, list(m.data)])
            commands += m.arbitration_id == command_id
            if commands == ticks:  # one command per tick: the loop has ticked this often
                ticked.touch()
t = threading.Thread(target=pump, daemon=True)
t.start()
rc = cli.main(["run", "--config", sys.argv[3]])
while (m := listener.recv(0.2)) is not None:
    frames.append([m.arbitration_id, m.is_extended_id, list(m.data)])
done.set()
t.join()
json.dump(frames, open(out, "w"))
sys.exit(rc)
"""


def test_the_service_process_notifies_systemd_and_stops_with_an_inactive_frame(tmp_path: Path) -> None:
    d = om.write_default_models(tmp_path / "models")
    cfg = _write_config(tmp_path, d, "svc-proc")
    notify = tmp_path / "notify"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(notify))
    rx.settimeout(30.0)
    env = dict(os.environ, NOTIFY_SOCKET=str(notify), WATCHDOG_USEC="100000", PYTHONPATH=str(REPO))
    env.pop("WATCHDOG_PID", None)
    frames_file, ticked = tmp_path / "frames.json", tmp_path / "ticked"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, "svc-proc", str(frames_file), str(cfg), str(ticked), "25"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert rx.recv(256).startswith(b"READY=1")
        assert rx.recv(256) == b"WATCHDOG=1"
        assert rx.recv(256) == b"WATCHDOG=1"  # keeps coming from the loop
        # stop once the loop has sent 25 commands (a tick each), however slow the host: not after a fixed time
        deadline = time.monotonic() + 30.0
        while not ticked.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.01)
        assert ticked.exists(), "the loop did not tick 25 times within 30 s"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    msgs = []
    rx.settimeout(0.5)
    try:
        while True:
            msgs.append(rx.recv(256))
    except TimeoutError:
        pass
    rx.close()
    assert b"STOPPING=1" in msgs

    records = [json.loads(line) for line in out.splitlines()]
    events = [r["event"] for r in records]
    assert events.count("start") == 1 and events[-1] == "stop"
    start = records[events.index("start")]
    assert set(start["model_sha256"]) == {"vh", "qh", "policy"} and "onnxruntime" in start["versions"]
    assert start["config"]["bus"]["channel"] == "svc-proc"
    stop = records[-1]
    assert stop["signal"] == "SIGTERM" and stop["ticks"] > 20
    assert len(records) < 15  # no per-tick records

    frames = json.loads(frames_file.read_text())
    codec = CanCodec()
    assert {f[0] for f in frames} <= codec.tx_ids and not any(f[1] for f in frames)
    commands = [f for f in frames if f[0] == codec.spec("REACHSTEER_Command").frame_id]
    import can

    last = codec.decode(can.Message(arbitration_id=commands[-1][0], data=bytes(commands[-1][2]), is_extended_id=False))
    assert last.values["cmd_active"] == 0
    statuses = [codec.decode(can.Message(arbitration_id=f[0], data=bytes(f[2]), is_extended_id=False)).values
                for f in frames if f[0] == codec.spec("REACHSTEER_Status").frame_id]
    assert len(commands) == len(statuses) + 1  # one command per tick, plus the final one
    assert all(s["mode"] == int(Mode.FAULT) for s in statuses)  # no vehicle on this bus: inputs time out


def _unit(path: Path) -> dict[str, dict[str, str]]:
    import configparser

    p = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    p.optionxform = str  # systemd keys are case-sensitive
    p.read(path)
    return {s: dict(p[s]) for s in p.sections()}


def test_the_systemd_unit_and_network_files() -> None:
    unit = _unit(REPO / "deploy" / "reachsteer.service")["Service"]
    assert unit["Type"] == "notify" and unit["Restart"] == "on-failure" and unit["RestartPreventExitStatus"] == "78"
    assert unit["CPUSchedulingPolicy"] == "fifo" and unit["LimitMEMLOCK"] == "infinity"
    assert int(unit["LimitRTPRIO"]) >= int(unit["CPUSchedulingPriority"])
    assert unit["ExecStart"].split()[1:4] == ["run", "--config", "/etc/reachsteer/controller.toml"]
    assert unit["WatchdogSec"].endswith("s") and float(unit["WatchdogSec"][:-1]) >= 0.5
    cfg = load_config(EXAMPLE)  # the example config asks for what the unit permits
    assert cfg.realtime.cpu_affinity == tuple(int(c) for c in unit["CPUAffinity"].split())
    assert cfg.realtime.sched_fifo_priority <= int(unit["LimitRTPRIO"])
    can0 = _unit(REPO / "deploy" / "can0.network")
    assert can0["Match"]["Name"] == "can0" and can0["CAN"]["BitRate"] == "500K"
    assert _unit(REPO / "deploy" / "vcan0.netdev")["NetDev"] == {"Name": "vcan0", "Kind": "vcan"}
    # the DBC's bus speed is the one networkd configures
    assert "500 kbit/s" in CanCodec().dbc_path.read_text()


def test_config_and_manifest_errors_read_alike(tmp_path) -> None:
    """Both name the first bad field and count the rest the same way."""
    from controller.config import ConfigError, parse_config
    from controller.manifest import ManifestError, load_manifest

    with pytest.raises(ConfigError) as c:
        parse_config({"loop": {"period_s": -1.0}, "logging": {"rate_limit_s": "x"}})
    path = tmp_path / "manifest.json"
    path.write_text('{"schema_version": "x", "created_utc": 3}')
    with pytest.raises(ManifestError) as m:
        load_manifest(path)
    for err in (c.value, m.value):
        assert err.field and err.field in str(err) and "more)" in str(err), str(err)
