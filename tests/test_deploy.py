"""Deployment: the systemd unit (verify, security, its hardening, the sandbox it builds), the
Dockerfile, the runtime set without torch, sd_notify over real sockets, the health probe."""

from __future__ import annotations

import json
import os
import platform
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import uuid
from collections.abc import Iterator
from ctypes.util import find_library
from pathlib import Path

import pytest

from companion.health import DEFAULT_STATUS_FILE, check_status, default_status_path, write_status
from companion.sdnotify import Notifier

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "systemd" / "handover-companion.service"
ENV_FILE = REPO / "systemd" / "handover-companion.env"
DOCKERFILE = REPO / "Dockerfile"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
INSTALLED_COMPANION = "/opt/handover-companion/venv/bin/companion"
needs_systemd_analyze = pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed")


def _run(*argv: str, env: dict[str, str] | None = None, cwd: Path = REPO,
         timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)


# ---------------------------------------------------------------- reading the unit and the Dockerfile


def unit_settings(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of every assignment, continuation lines joined, in order."""
    out: list[tuple[str, str, str]] = []
    section, pending = "", ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line[0] in "#;"):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def unit_values(key: str) -> list[str]:
    return [v for _, k, v in unit_settings(UNIT.read_text()) if k == key]


def unit_value(key: str) -> str:
    values = unit_values(key)
    assert len(values) == 1, f"{key}: expected one assignment, got {values}"
    return values[0]


def exec_start() -> list[str]:
    """ExecStart's words, the unit's specifiers resolved as for a system unit."""
    return shlex.split(unit_value("ExecStart").replace("%S", "/var/lib").replace("%t", "/run"))


def env_file(path: Path = ENV_FILE) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), f"{path}: not KEY=value: {line!r}"
            out[key] = value
    return out


def docker_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in DOCKERFILE.read_text().splitlines():
        line = raw.strip()
        if line.startswith("#") or (not line and not pending):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def docker_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for word, rest in docker_instructions():
        if word == "ENV":
            env.update(dict(item.split("=", 1) for item in shlex.split(rest)))
    return env


# ---------------------------------------------------------------- the systemd unit


@needs_systemd_analyze
def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    # verify wants ExecStart's binary to exist: point it at the companion of this environment
    binary = Path(sys.executable).with_name("companion")
    real = str(binary) if binary.exists() else sys.executable
    text = UNIT.read_text()
    assert INSTALLED_COMPANION in text
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace(INSTALLED_COMPANION, real))
    r = _run(str(SYSTEMD_ANALYZE), "verify", str(unit))
    # systemd warns (unknown key, bad value) on stderr and still exits 0: both must be clean
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr


@needs_systemd_analyze
def test_verify_would_catch_a_mistake(tmp_path: Path) -> None:
    unit = tmp_path / UNIT.name
    unit.write_text(UNIT.read_text().replace(INSTALLED_COMPANION, sys.executable)
                    .replace("ProtectSystem=strict", "ProtectSystem=strictly"))
    r = _run(str(SYSTEMD_ANALYZE), "verify", str(unit))
    assert "ProtectSystem" in r.stderr or "protect system" in r.stderr.lower()


@needs_systemd_analyze
def test_security_exposure_is_low(tmp_path: Path) -> None:
    unit = tmp_path / UNIT.name
    unit.write_text(UNIT.read_text().replace(INSTALLED_COMPANION, sys.executable))
    r = _run(str(SYSTEMD_ANALYZE), "security", "--offline=true", "--no-pager", str(unit))
    if "offline" in r.stderr and r.returncode != 0:
        pytest.skip(f"systemd-analyze security --offline not supported here: {r.stderr.strip()}")
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.0, r.stdout  # 1.6 "OK" with systemd 252; 10 is a plain unit


def test_unit_is_a_notify_service_with_a_watchdog_that_restarts() -> None:
    assert unit_value("Type") == "notify"
    assert unit_value("NotifyAccess") == "main"
    assert int(unit_value("WatchdogSec")) == 10
    assert unit_value("Restart") == "on-failure"
    assert unit_value("RestartSec") == "2"
    assert unit_value("WantedBy") == "multi-user.target"


def test_unit_runs_unprivileged_with_hardening() -> None:
    assert unit_value("User") == "handover" and unit_value("Group") == "handover"
    assert "dialout" in unit_value("SupplementaryGroups").split()
    expected = {
        "NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
        "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectKernelLogs": "yes",
        "ProtectControlGroups": "yes", "ProtectClock": "yes", "ProtectHostname": "yes",
        "RestrictNamespaces": "yes", "LockPersonality": "yes", "MemoryDenyWriteExecute": "yes",
        "RestrictRealtime": "yes", "RestrictSUIDSGID": "yes", "SystemCallArchitectures": "native",
        "CapabilityBoundingSet": "", "AmbientCapabilities": "", "DevicePolicy": "closed",
        "UMask": "0027", "SystemCallErrorNumber": "EPERM",
    }
    for key, value in expected.items():
        assert unit_value(key) == value, key
    assert unit_values("SystemCallFilter")[0] == "@system-service"
    assert set(unit_value("RestrictAddressFamilies").split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    assert unit_value("MemoryMax").endswith("M") and int(unit_value("MemoryMax")[:-1]) <= 512
    assert "DynamicUser" not in {k for _, k, _ in unit_settings(UNIT.read_text())}


def test_unit_allows_the_serial_ports_and_no_other_device() -> None:
    assert unit_value("PrivateDevices") == "no"  # a private /dev would have no serial port
    allowed = {tuple(v.split()) for v in unit_values("DeviceAllow")}
    assert allowed == {(f"char-{c}", "rw") for c in ("ttyS", "ttyUSB", "ttyACM", "ttyAMA")}


def test_unit_paths_are_its_own_directories() -> None:
    argv = exec_start()
    assert argv[:2] == [INSTALLED_COMPANION, "run"]
    assert argv[-1] == "$EXTRA_ARGS"
    flags = dict(zip(argv[2:-1:2], argv[3:-1:2], strict=True))
    state = unit_value("StateDirectory").split()[0]
    assert Path(flags["--events-dir"]).is_relative_to(Path("/var/lib") / state)
    assert flags["--status-file"] == f"/run/{unit_value('RuntimeDirectory')}/status.json"
    # the file `companion health` reads by default from a shell on the host
    assert Path(flags["--status-file"]) == DEFAULT_STATUS_FILE
    assert unit_value("EnvironmentFile") == "/etc/handover-companion/handover-companion.env"
    assert unit_value("WorkingDirectory") == "/opt/handover-companion"


def test_env_file_sets_the_required_options_and_leaves_mqtt_off() -> None:
    env = env_file()
    assert env["HANDOVER_CONNECTION"] == "udpin:0.0.0.0:14540"
    assert env["HANDOVER_AIRFRAME"] == "/etc/handover-companion/airframe.yaml"
    assert env["HANDOVER_MODEL"] == "/opt/handover-companion/models/sdp"
    assert env["HANDOVER_MQTT"] == "" and env["EXTRA_ARGS"] == ""


def _parsed_run(argv: list[str], env: dict[str, str]) -> dict[str, object]:
    """``companion run``'s parsed options (the service is not started) under ``env``."""
    code = ("import json, sys\nfrom companion.cli import build_parser\n"
            "a = build_parser().parse_args(sys.argv[1:])\n"
            "print(json.dumps({k: v for k, v in vars(a).items() "
            "if isinstance(v, str | int | float | bool | list | None)}))")
    clean = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}
    r = _run(sys.executable, "-c", code, "run", *argv, env={**clean, **env})
    assert r.returncode == 0, r.stderr
    parsed: dict[str, object] = json.loads(r.stdout)
    return parsed


def _has_run_command() -> bool:
    from companion.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return "run" in (sub.choices or {})


def test_companion_run_takes_what_the_unit_and_the_image_give_it() -> None:
    if not _has_run_command():
        pytest.skip("`companion run` is not registered in companion.cli yet")
    unit = _parsed_run(exec_start()[2:-1], env_file())
    assert unit["connection"] == "udpin:0.0.0.0:14540"
    assert unit["airframe"] == "/etc/handover-companion/airframe.yaml"
    assert not unit["mqtt"]  # HANDOVER_MQTT= is "no MQTT"
    assert unit["events_dir"] == "/var/lib/handover-companion/events"
    assert unit["status_file"] == "/run/handover-companion/status.json"
    image = _parsed_run([], docker_env())
    assert image["connection"] == "udpin:0.0.0.0:14540"
    assert image["airframe"] == "/etc/handover-companion/airframe.yaml"
    assert image["events_dir"] == "/var/lib/handover-companion/events"
    assert image["status_file"] == str(default_status_path(docker_env()))


# ---------------------------------------------------------------- the unit's sandbox, emulated

_LAUNCH = r"""
import ctypes, json, os, sys
cfg = json.loads(sys.argv[1])
lib = ctypes.CDLL(cfg["libseccomp"], use_errno=True)
class Cmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("a", ctypes.c_uint64), ("b", ctypes.c_uint64)]
lib.seccomp_init.restype = ctypes.c_void_p
lib.seccomp_init.argtypes = [ctypes.c_uint32]
lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                       ctypes.POINTER(Cmp)]
lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
lib.seccomp_load.argtypes = [ctypes.c_void_p]
ALLOW, KILL_PROCESS, EQ, GE, MASKED_EQ = 0x7FFF0000, 0x80000000, 4, 5, 7
def errno(e): return 0x00050000 | e
def rule(ctx, action, name, *cmps):
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr >= 0:
        arr = (Cmp * max(len(cmps), 1))(*[Cmp(*c) for c in cmps])
        assert lib.seccomp_rule_add_array(ctx, action, nr, len(cmps), arr) == 0, name
assert ctypes.CDLL(None).prctl(38, 1, 0, 0, 0) == 0  # PR_SET_NO_NEW_PRIVS: NoNewPrivileges=yes
# MemoryDenyWriteExecute=yes, the rules systemd adds; RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6
ctx = lib.seccomp_init(ALLOW)
rule(ctx, errno(1), "mmap", (2, MASKED_EQ, 6, 6))  # PROT_WRITE | PROT_EXEC
rule(ctx, errno(1), "mprotect", (2, MASKED_EQ, 4, 4))  # PROT_EXEC
rule(ctx, errno(1), "pkey_mprotect", (2, MASKED_EQ, 4, 4))
rule(ctx, errno(1), "shmat", (2, MASKED_EQ, 0o100000, 0o100000))  # SHM_EXEC
for family in range(46):
    if family not in cfg["families"]:
        rule(ctx, errno(97), "socket", (0, EQ, family, 0))  # EAFNOSUPPORT
rule(ctx, errno(97), "socket", (0, GE, 46, 0))
assert lib.seccomp_load(ctx) == 0
# SystemCallFilter=: the allow list, last (it does not allow seccomp() itself). A call outside
# it kills the process here, where the unit answers EPERM: any such call fails the test.
ctx = lib.seccomp_init(KILL_PROCESS)
for name in cfg["allow"]:
    rule(ctx, ALLOW, name)
assert lib.seccomp_load(ctx) == 0
os.execv(sys.executable, [sys.executable, *sys.argv[2:]])
"""

_WORKLOAD = r"""
import asyncio, mmap, os, socket, tempfile
import numpy as np
import aiomqtt
from companion.detector import Detector
from companion.health import check_status, write_status
from companion.messages import Received
from companion.model import load_model
from companion.pipeline import FeaturePipeline
from companion.profile import load_profile
from companion.sdnotify import Notifier
from companion.sim import simulate
from companion.transport import open_transport

a = np.random.default_rng(0).standard_normal((600, 600))  # OpenBLAS, its threads and buffers
assert np.isfinite(np.linalg.solve(a + 600 * np.eye(600), a @ a).sum())
air, base = load_profile("airframes/f550-hexa.yaml"), load_profile("airframes/qdrone-base.yaml")
det = Detector(load_model("models/sdp"))
run = simulate(air, "sdp", 3, duration_s=12.0)
fired = []
for chunk in FeaturePipeline(air, base).stream((Received(1, 1, m) for _, m in run.messages), every=16):
    for batch in chunk:
        fired.extend(det.push(batch))
assert fired, "the detector must fire on the pull"
tmp = tempfile.mkdtemp()
sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
sock.bind(tmp + "/notify")
notify = Notifier({"NOTIFY_SOCKET": tmp + "/notify"})
assert notify.ready("up") and notify.watchdog(), notify.last_error
write_status(tmp + "/status.json", {"healthy": True, "state": "hover"})
assert check_status(tmp + "/status.json", 5.0)[0]
for what, attempt in (("W+X memory", lambda: mmap.mmap(-1, 4096, prot=7)),
                      ("AF_PACKET", lambda: socket.socket(socket.AF_PACKET, socket.SOCK_RAW))):
    try:
        attempt()
    except OSError:
        pass
    else:
        raise SystemExit(f"the sandbox allowed {what}: not the unit's sandbox")

async def links():
    rx = await open_transport("udpin:127.0.0.1:0")
    tx = await open_transport(f"udpout:127.0.0.1:{rx.local_address[1]}")
    await tx.send(b"udp")
    assert await asyncio.wait_for(rx.recv(), 5) == b"udp"
    server = await open_transport("tcpin:127.0.0.1:0")
    client = await open_transport(f"tcp:127.0.0.1:{server.local_address[1]}")
    await client.send(b"tcp")
    assert await asyncio.wait_for(server.recv(), 5) == b"tcp"
    master, slave = os.openpty()
    serial = await open_transport(f"serial:{os.ttyname(slave)}:921600")
    os.write(master, b"serial")
    assert await asyncio.wait_for(serial.recv(), 5) == b"serial"
    for t in (rx, tx, server, client, serial):
        await t.close()
    try:  # name resolution and a TCP connect as aiomqtt makes them; nobody listens on port 1
        async with aiomqtt.Client("localhost", 1, timeout=2):
            pass
    except aiomqtt.MqttError:
        pass

asyncio.run(links())
print("sandboxed runtime OK")
"""


def _syscall_groups() -> dict[str, list[str]]:
    assert SYSTEMD_ANALYZE is not None
    out = _run(SYSTEMD_ANALYZE, "syscall-filter").stdout
    groups: dict[str, list[str]] = {}
    current = ""
    for line in out.splitlines():
        name = line.strip()
        if not name or name.startswith("#"):
            continue
        if not line[0].isspace():
            current = name
            groups[current] = []
        else:
            groups[current].append(name)
    return groups


def _expand(groups: dict[str, list[str]], names: list[str]) -> set[str]:
    out: set[str] = set()
    for n in names:
        out |= _expand(groups, groups[n]) if n.startswith("@") else {n}
    return out


def unit_syscall_allow_list() -> set[str]:
    """The system calls the unit's SystemCallFilter= lines allow, as systemd combines them."""
    groups = _syscall_groups()
    allowed: set[str] = set()
    for value in unit_values("SystemCallFilter"):
        if value.startswith("~"):
            allowed -= _expand(groups, value[1:].split())
        else:
            allowed |= _expand(groups, value.split())
    return allowed


def _sandboxed(code: str) -> subprocess.CompletedProcess[str]:
    families = {"AF_UNIX": 1, "AF_INET": 2, "AF_INET6": 10}
    cfg = {"libseccomp": find_library("seccomp"), "allow": sorted(unit_syscall_allow_list()),
           "families": [families[f] for f in unit_value("RestrictAddressFamilies").split()]}
    return _run(sys.executable, "-c", _LAUNCH, json.dumps(cfg), "-c", code,
                env={**os.environ, "OPENBLAS_NUM_THREADS": "4"}, timeout=300)


needs_seccomp = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None or find_library("seccomp") is None or sys.platform != "linux"
    or platform.machine() not in ("x86_64", "aarch64"),
    reason="needs Linux (x86_64 or aarch64), libseccomp and systemd-analyze")


@needs_seccomp
def test_runtime_works_inside_the_units_system_call_filter_and_w_xor_x() -> None:
    r = _sandboxed(_WORKLOAD)
    assert r.returncode == 0 and "sandboxed runtime OK" in r.stdout, (
        f"exit {r.returncode} (-{int(signal.SIGSYS)}: a system call outside SystemCallFilter=)\n"
        f"{r.stdout[-2000:]}{r.stderr[-4000:]}")


@needs_seccomp
def test_the_service_starts_and_stops_inside_the_units_sandbox(tmp_path: Path) -> None:
    if not _has_run_command():
        pytest.skip("`companion run` is not registered in companion.cli yet")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    families = {"AF_UNIX": 1, "AF_INET": 2, "AF_INET6": 10}
    cfg = {"libseccomp": find_library("seccomp"), "allow": sorted(unit_syscall_allow_list()),
           "families": [families[f] for f in unit_value("RestrictAddressFamilies").split()]}
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}, **env_file(),
           "HANDOVER_CONNECTION": f"udpin:127.0.0.1:{port}", "HANDOVER_AIRFRAME": "airframes/f550-hexa.yaml",
           "HANDOVER_MODEL": "models/sdp", "NOTIFY_SOCKET": str(tmp_path / "notify"),
           "WATCHDOG_USEC": "2000000", **{k: v for k, v in (u.split("=", 1) for u in
                                                            unit_value("Environment").split())}}
    status = tmp_path / "status.json"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(tmp_path / "notify"))
        sock.settimeout(60)
        proc = subprocess.Popen(
            [sys.executable, "-c", _LAUNCH, json.dumps(cfg), "-m", "companion.cli", "run", "--dry-run",
             "--events-dir", str(tmp_path / "events"), "--status-file", str(status)],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            got = [sock.recv(4096)]
            assert got[0].startswith(b"READY=1"), got
            got.append(sock.recv(4096))
            assert got[-1] == b"WATCHDOG=1", got
            deadline = time.monotonic() + 10
            while not status.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            _, why = check_status(status, 5.0)  # fresh and readable; unhealthy while no autopilot talks
            assert why.startswith(("healthy", "unhealthy")), why
            proc.send_signal(signal.SIGTERM)
            while (msg := sock.recv(4096)) == b"WATCHDOG=1":
                pass
            assert msg.startswith(b"STOPPING=1"), msg
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, f"exit {proc.returncode}\n{out[-4000:]}"


@needs_seccomp
def test_the_emulated_filter_is_in_force() -> None:
    r = _sandboxed("import os; os.setuid(0)")  # @privileged: not in the unit's list
    assert r.returncode == -signal.SIGSYS, r.stderr


# ---------------------------------------------------------------- the Dockerfile


def test_dockerfile_builds_a_slim_non_root_runtime_image() -> None:
    ins = docker_instructions()
    args = dict(re.findall(r"(\w+)=(\S+)", " ".join(r for w, r in ins if w == "ARG")))
    bases = [re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], r.split()[0]) for w, r in ins if w == "FROM"]
    assert len(bases) == 2 and all(re.fullmatch(r"python:3\.11-slim(-bookworm)?", b) for b in bases), bases
    final = ins[max(i for i, (w, _) in enumerate(ins) if w == "FROM"):]
    users = [r for w, r in final if w == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), users
    assert users[-1] == "10001"  # numeric (runAsNonRoot can check it), no group: dialout is kept
    runs = " ".join(r for w, r in final if w == "RUN")
    assert "useradd" in runs and "--uid 10001" in runs and "--groups dialout" in runs
    assert json.loads(next(r for w, r in final if w == "ENTRYPOINT")) == ["companion", "run"]
    health = next(r for w, r in final if w == "HEALTHCHECK")
    assert "companion.health" in health or "companion health" in health
    assert [r for w, r in final if w == "EXPOSE"] == ["14540/udp"]
    assert json.loads(next(r for w, r in final if w == "VOLUME")) == ["/var/lib/handover-companion"]
    copies = [r.split() for w, r in final if w == "COPY"]
    assert ["airframes", "/opt/handover-companion/airframes"] in copies
    assert ["models", "/opt/handover-companion/models"] in copies


def test_dockerfile_installs_the_runtime_set_only() -> None:
    ins = docker_instructions()
    everything = " ".join(r for w, r in ins if w in ("RUN", "ENV", "ARG")).lower()
    for word in ("torch", "[train", "[dev", "[plot", "train]", "dev]", "requirements", "tqdm"):
        assert word not in everything, word
    installs = [r for w, r in ins if w == "RUN" and "pip install" in r]
    assert len(installs) == 1 and "--no-index" in installs[0]
    assert re.search(r"\bhandover-companion(\s|$)", installs[0])  # the package, no extras


def test_dockerfile_settings_match_the_health_probe() -> None:
    env = docker_env()
    assert env["HANDOVER_STATUS_FILE"] == "/run/handover-companion/status.json"
    assert "--status-file" not in next(r for w, r in docker_instructions() if w == "HEALTHCHECK")
    assert default_status_path(env) == Path(env["HANDOVER_STATUS_FILE"])
    assert env["HANDOVER_MODEL"].startswith("/opt/handover-companion/models/")
    assert (REPO / env["HANDOVER_MODEL"].removeprefix("/opt/handover-companion/") / "model.json").exists()
    assert "OPENBLAS_NUM_THREADS" in env and env.get("PYTHONUNBUFFERED") == "1"


def test_dockerignore_sends_only_what_the_image_needs() -> None:
    patterns = [p for p in (REPO / ".dockerignore").read_text().splitlines() if p and not p.startswith("#")]
    assert patterns[0] == "*"
    assert {"!pyproject.toml", "!README.md", "!companion", "!airframes", "!models"} <= set(patterns)


# ---------------------------------------------------------------- the runtime set: no torch


def test_runtime_dependencies_have_no_training_or_dev_packages() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = {re.split(r"[<>=!~ \[;]", d, maxsplit=1)[0].lower() for d in project["dependencies"]}
    assert names == {"numpy", "scipy", "pyyaml", "pymavlink", "safetensors", "pyserial", "aiomqtt",
                     "onnxruntime"}
    assert "torch" in " ".join(project["optional-dependencies"]["train"])


_RUNTIME = ("companion.detector", "companion.lstm", "companion.model", "companion.pipeline", "companion.link",
            "companion.transport", "companion.vehicle", "companion.sdnotify", "companion.health")
# the service's modules, imported too where they exist (they are being written)
_SERVICE = ("companion.service", "companion.runcli", "companion.mqtt", "companion.events",
            "companion.interaction")


def test_runtime_path_does_not_import_torch_nor_scipy_signal() -> None:
    code = (f"import {', '.join(_RUNTIME)}\n"
            "import importlib, importlib.util, sys\n"
            f"for m in {_SERVICE!r}:\n"
            "    if importlib.util.find_spec(m):\n"
            "        importlib.import_module(m)\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n"
            # nor scipy.signal: 2.3 s of start-up and 70 MB on a slow core (companion/sos.py)
            "assert 'scipy.signal' not in sys.modules, 'scipy.signal was imported'\n")
    r = _run(sys.executable, "-c", code)
    assert r.returncode == 0, r.stderr


def test_the_cli_works_where_torch_is_not_installed(tmp_path: Path) -> None:
    # as in the image: torch (and the other training and plotting packages) cannot be imported
    code = ("import sys\n"
            "class NotInstalled:\n"
            "    @staticmethod\n"
            "    def find_spec(name, path=None, target=None):\n"
            "        if name.split('.')[0] in ('torch', 'tqdm', 'matplotlib'):\n"
            "            raise ModuleNotFoundError(f'No module named {name!r}')\n"
            "sys.meta_path.insert(0, NotInstalled)\n"
            "from companion.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    write_status(tmp_path / "status.json", {"healthy": True, "state": "idle"})
    r = _run(sys.executable, "-c", code, "health", "--status-file", str(tmp_path / "status.json"))
    assert r.returncode == 0 and r.stdout.startswith("healthy"), r.stdout + r.stderr


# ---------------------------------------------------------------- sd_notify, over real sockets


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify")
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()


def test_notifications_arrive_as_systemd_reads_them(notify_socket: tuple[socket.socket, str]) -> None:
    sock, path = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("waiting for the autopilot")
    assert n.watchdog()
    assert n.status("hovering,\narmed")
    assert n.stopping()
    got = [sock.recv(4096) for _ in range(4)]
    assert got == [b"READY=1\nSTATUS=waiting for the autopilot", b"WATCHDOG=1",
                   b"STATUS=hovering, armed", b"STOPPING=1"]  # a newline would start a new key
    assert (n.sent, n.failures) == (4, 0)
    assert n.ready() and sock.recv(4096) == b"READY=1"
    n.close()


def test_abstract_socket() -> None:
    name = f"handover-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2.0)
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready() and n.watchdog()
        assert [sock.recv(64), sock.recv(64)] == [b"READY=1", b"WATCHDOG=1"]


def test_without_notify_socket_every_call_is_a_no_op() -> None:
    n = Notifier({})
    assert not n.enabled
    assert n.watchdog_interval_s is None
    assert not n.ready("x") and not n.status("x") and not n.watchdog() and not n.stopping()
    assert (n.sent, n.failures, n.last_error) == (0, 0, None)
    assert not Notifier({"NOTIFY_SOCKET": "vsock:2:1234", "WATCHDOG_USEC": "1000000"}).enabled


def test_default_environment_is_os_environ(monkeypatch: pytest.MonkeyPatch,
                                           notify_socket: tuple[socket.socket, str]) -> None:
    sock, path = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    assert Notifier().ready() and sock.recv(64) == b"READY=1"
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not Notifier().enabled


@pytest.mark.parametrize(("env", "expected"), [
    ({"WATCHDOG_USEC": "10000000"}, 10.0),
    ({"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": str(os.getpid())}, 2.5),
    ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
    ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "x"}, None),
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "-5"}, None),
    ({"WATCHDOG_USEC": "ten"}, None),
    ({}, None),
])
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert Notifier({"NOTIFY_SOCKET": "/run/systemd/notify", **env}).watchdog_interval_s == expected
    assert Notifier(env).watchdog_interval_s is None  # no socket to ping


def test_a_vanished_socket_is_counted_not_raised(notify_socket: tuple[socket.socket, str]) -> None:
    sock, path = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.ready()
    sock.close()
    os.unlink(path)
    assert not n.watchdog()
    assert not n.stopping()
    assert (n.sent, n.failures) == (1, 2)
    assert n.last_error is not None and "FileNotFoundError" in n.last_error
    never = Notifier({"NOTIFY_SOCKET": path + "-never-bound"})
    assert not never.ready() and never.failures == 1


# ---------------------------------------------------------------- the status file and the probe


def test_fresh_healthy_status(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    write_status(path, {"healthy": True, "state": "hover", "detections": 0})
    ok, why = check_status(path, 5.0)
    assert ok and why.startswith("healthy (state hover)"), why
    record = json.loads(path.read_text())
    assert record["pid"] == os.getpid() and abs(record["updated_mono_s"] - time.monotonic()) < 5
    assert record["detections"] == 0
    assert path.stat().st_mode & 0o777 == 0o644  # an operator needs no sudo to check
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]  # no temporary file left


def test_write_status_replaces_the_file_and_leaves_nothing_on_error(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    write_status(path, {"healthy": True, "state": "a"})
    write_status(path, {"healthy": False, "state": "b"})
    assert json.loads(path.read_text())["state"] == "b"
    with pytest.raises(TypeError):
        write_status(path, {"healthy": True, "state": object()})
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]
    assert json.loads(path.read_text())["state"] == "b"
    with pytest.raises(OSError):
        write_status(tmp_path / "missing" / "status.json", {"healthy": True})


def _write_raw(path: Path, **fields: object) -> None:
    path.write_text(json.dumps(fields))


def test_stale_status(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    _write_raw(path, healthy=True, state="hover", updated_mono_s=time.monotonic() - 60)
    ok, why = check_status(path, 5.0)
    assert not ok and "stale" in why and "60" in why, why


def test_status_from_an_earlier_boot(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    _write_raw(path, healthy=True, updated_mono_s=time.monotonic(), boot_id="00000000-dead-beef")
    ok, why = check_status(path, 5.0)
    if Path("/proc/sys/kernel/random/boot_id").exists():
        assert not ok and "reboot" in why, why
    _write_raw(path, healthy=True, updated_mono_s=time.monotonic() + 3600)  # no boot id
    ok, why = check_status(path, 5.0)
    assert not ok and "another boot" in why, why


def test_unhealthy_status_says_why(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    write_status(path, {"healthy": False, "state": "hover", "reason": "no telemetry for 3.2 s"})
    ok, why = check_status(path, 5.0)
    assert not ok and why == "unhealthy (state hover): no telemetry for 3.2 s"
    write_status(path, {"healthy": False, "state": "hover", "telemetry_healthy": True,
                        "event_log_healthy": False})
    ok, why = check_status(path, 5.0)
    assert not ok and why == "unhealthy (state hover): event_log_healthy false"


@pytest.mark.parametrize(("content", "expected"), [
    (None, "no status file"),
    ("{", "corrupt status file: not JSON"),
    ("[]", "expected a JSON object"),
    ('{"healthy": true}', "updated_mono_s: expected a number"),
    ('{"healthy": "yes", "updated_mono_s": 1}', "healthy: expected true or false"),
])
def test_missing_or_corrupt_status(tmp_path: Path, content: str | None, expected: str) -> None:
    path = tmp_path / "status.json"
    if content is not None:
        path.write_text(content)
    ok, why = check_status(path, 5.0)
    assert not ok and expected in why and str(path) in why, why


def test_default_status_path() -> None:
    assert default_status_path({}) == DEFAULT_STATUS_FILE == Path("/run/handover-companion/status.json")
    assert default_status_path({"RUNTIME_DIRECTORY": "/run/x:/run/y"}) == Path("/run/x/status.json")
    assert default_status_path({"HANDOVER_STATUS_FILE": "/tmp/s.json", "RUNTIME_DIRECTORY": "/run/x"}) \
        == Path("/tmp/s.json")


_PROBES = {"companion health": [sys.executable, "-m", "companion.cli", "health"],
           "python -m companion.health": [sys.executable, "-m", "companion.health"]}


@pytest.mark.parametrize("probe", list(_PROBES))
def test_health_command_exit_status(tmp_path: Path, probe: str) -> None:
    path = tmp_path / "status.json"

    def health(*extra: str) -> subprocess.CompletedProcess[str]:
        return _run(*_PROBES[probe], "--status-file", str(path), *extra)

    r = health()
    assert r.returncode == 1 and "no status file" in r.stdout
    write_status(path, {"healthy": True, "state": "hover"})
    r = health()
    assert r.returncode == 0 and r.stdout.startswith("healthy"), r.stdout + r.stderr
    assert len(r.stdout.splitlines()) == 1
    r = health("--max-age", "0.001")
    assert r.returncode == 1 and "stale" in r.stdout
    write_status(path, {"healthy": False, "state": "lost", "reason": "autopilot silent"})
    r = health()
    assert r.returncode == 1 and r.stdout.strip() == "unhealthy (state lost): autopilot silent"
    r = health("--max-age", "-1")
    assert r.returncode == 2 and "positive" in r.stderr


def test_health_probe_reads_the_status_file_from_the_environment(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    write_status(path, {"healthy": True, "state": "hover"})
    env = {**os.environ, "HANDOVER_STATUS_FILE": str(path)}
    assert _run(*_PROBES["python -m companion.health"], env=env).returncode == 0
    env = {**os.environ, "RUNTIME_DIRECTORY": str(tmp_path)}
    env.pop("HANDOVER_STATUS_FILE", None)
    assert _run(*_PROBES["python -m companion.health"], env=env).returncode == 0
