"""sd_notify datagrams on a test socket (path and abstract namespace), watchdog interval, real-time set-up."""

from __future__ import annotations

import gc
import os
import socket
import uuid
from pathlib import Path

import pytest

from controller.rt import RealtimeConfig, apply_realtime, freeze_gc
from controller.sdnotify import SdNotifier


def _receiver(address: str | bytes) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(2.0)
    return s


def test_messages_arrive_on_a_filesystem_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    with _receiver(path) as rx:
        n = SdNotifier({"NOTIFY_SOCKET": path})
        assert n.enabled
        assert n.ready(status="tick 100 Hz") and n.watchdog() and n.stopping()
        assert rx.recv(256) == b"READY=1\nSTATUS=tick 100 Hz"
        assert rx.recv(256) == b"WATCHDOG=1"
        assert rx.recv(256) == b"STOPPING=1"
        n.close()


def test_messages_arrive_on_an_abstract_socket() -> None:
    name = f"reachsteer-test-{uuid.uuid4().hex}"
    with _receiver(b"\0" + name.encode()) as rx:
        n = SdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.watchdog()
        assert rx.recv(256) == b"WATCHDOG=1"
        n.close()


def test_without_systemd_every_call_is_a_no_op() -> None:
    n = SdNotifier({})
    assert not n.enabled and not n.ready() and n.watchdog_interval_s is None


def test_a_vanished_socket_does_not_raise(tmp_path: Path) -> None:
    n = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert n.notify("WATCHDOG=1") is False


@pytest.mark.parametrize(
    ("env", "want_s"),
    [
        ({"WATCHDOG_USEC": "2000000"}, 1.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, 1.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
    ],
)
def test_watchdog_interval_is_half_of_watchdog_sec(env: dict[str, str], want_s: float | None) -> None:
    assert SdNotifier(env).watchdog_interval_s == want_s


def test_nothing_configured_applies_nothing() -> None:
    assert apply_realtime(RealtimeConfig()) == []


def test_affinity_is_applied_and_refusals_are_reported() -> None:
    before = os.sched_getaffinity(0)
    try:
        cpu = min(before)
        out = {o.step: o for o in apply_realtime(RealtimeConfig(cpu_affinity=(cpu,), sched_fifo_priority=10))}
        assert out["cpu_affinity"].applied and os.sched_getaffinity(0) == {cpu}
        # Without CAP_SYS_NICE the scheduler change is refused and reported; with it, it applies.
        fifo = out["sched_fifo"]
        assert fifo.applied == (os.sched_getscheduler(0) == os.SCHED_FIFO)
        if not fifo.applied:
            assert "CAP_SYS_NICE" in fifo.detail
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, before)


def test_impossible_affinity_is_reported_not_raised() -> None:
    (o,) = apply_realtime(RealtimeConfig(cpu_affinity=(4095,)))
    assert o.step == "cpu_affinity" and not o.applied


def test_freeze_gc_disables_collection() -> None:
    was_enabled = gc.isenabled()
    try:
        freeze_gc()
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def test_mlockall_is_applied_as_reported() -> None:
    """The outcome against the kernel's own account (VmLck in /proc): reported applied only if pages
    are locked, reported refused only if none are. In a child: MCL_FUTURE would make every later
    allocation of the test process count against RLIMIT_MEMLOCK."""
    import subprocess
    import sys

    code = (
        "from controller.rt import RealtimeConfig, apply_realtime\n"
        "(o,) = apply_realtime(RealtimeConfig(mlockall=True))\n"
        "lck = [l.split()[1] for l in open('/proc/self/status') if l.startswith('VmLck')][0]\n"
        "print(o.applied, lck, o.detail)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2]).stdout
    applied, locked_kb, detail = out.split(" ", 2)
    if applied == "True":
        assert int(locked_kb) > 0, out
    else:
        assert applied == "False" and int(locked_kb) == 0 and "LimitMEMLOCK" in detail, out


def test_a_refused_mlockall_is_reported_with_the_reason(monkeypatch) -> None:
    import ctypes
    import errno

    from controller import rt

    class _Libc:
        @staticmethod
        def mlockall(flags: int) -> int:
            assert flags == 3  # MCL_CURRENT | MCL_FUTURE
            return -1

    monkeypatch.setattr(rt.ctypes, "CDLL", lambda *a, **k: _Libc())
    monkeypatch.setattr(ctypes, "get_errno", lambda: errno.ENOMEM)
    (o,) = apply_realtime(RealtimeConfig(mlockall=True))
    assert (o.step, o.applied) == ("mlockall", False)
    assert os.strerror(errno.ENOMEM) in o.detail and "LimitMEMLOCK" in o.detail


def test_sched_fifo_is_applied_as_reported() -> None:
    """Checked against the kernel: applied means SCHED_FIFO at the priority asked for; refused means
    the kernel refuses the same call made directly (the oracle), and says why."""
    try:
        (o,) = apply_realtime(RealtimeConfig(sched_fifo_priority=10))
        assert o.step == "sched_fifo"
        if o.applied:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 10
        else:
            assert os.sched_getscheduler(0) != os.SCHED_FIFO and "CAP_SYS_NICE" in o.detail
            with pytest.raises(PermissionError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def test_a_refused_sched_fifo_is_reported_with_the_reason(monkeypatch) -> None:
    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    (o,) = apply_realtime(RealtimeConfig(sched_fifo_priority=10))
    assert not o.applied and "Operation not permitted" in o.detail and "CAP_SYS_NICE" in o.detail
