"""A real mosquitto broker for the MQTT tests, on a free localhost port.

Fixtures (registered for every test file by ``tests/conftest.py``; each one starts a fresh
broker for the test and stops it after):

``mosquitto``       anonymous, plain TCP
``mosquitto_auth``  a password file (user ``companion``, password in ``broker.password``);
                    anonymous clients refused. Skipped without ``mosquitto_passwd``.
``mosquitto_tls``   TLS with a CA and a server certificate made at test time (``broker.ca_file``;
                    the certificate names ``localhost`` and ``127.0.0.1``); anonymous.
                    Skipped without the ``openssl`` command.

Each yields a :class:`Broker`: ``host``, ``port``, ``url`` (``mqtt://`` or ``mqtts://``),
credentials and ``ca_file``; ``stop()`` and ``start()`` (same port, retained messages lost:
the broker keeps nothing on disk) to test reconnection; ``client()`` for an ``aiomqtt.Client``
a test can subscribe with; ``log()`` for what the broker said (every log type, SUBSCRIBE
lines included). :func:`start_broker` makes other variants (``client_certs=True``: the broker
requires a client certificate, see ``broker.client_cert``/``broker.client_key``).

Without mosquitto the tests that ask for a broker are skipped with :data:`SKIP_REASON`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

__all__ = [
    "SKIP_REASON",
    "Broker",
    "broker_running",
    "find_mosquitto",
    "make_certificates",
    "mosquitto",
    "mosquitto_auth",
    "mosquitto_tls",
    "start_broker",
]

SKIP_REASON = "mosquitto not installed (make test installs it when run as root)"
USERNAME = "companion"
PASSWORD = "pull-to-release"


def find_mosquitto() -> str | None:
    """The mosquitto executable, or None."""
    found = shutil.which("mosquitto")
    if found:
        return found
    return "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@dataclass
class Certificates:
    """PEM files made by :func:`make_certificates`."""

    ca_file: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path


def make_certificates(directory: Path) -> Certificates:
    """A throw-away CA, a server certificate for localhost/127.0.0.1 and a client certificate,
    made with the ``openssl`` command (skips the test when it is missing)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl not installed: cannot make TLS certificates")
    directory.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]

    def run(*args: str) -> None:
        done = subprocess.run([openssl, *args], cwd=directory, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"openssl {' '.join(args)} failed: {done.stderr}")

    ca_extensions = [
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
    ]
    run(
        "req",
        "-x509",
        *ec,
        *ca_extensions,
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
        "-days",
        "2",
        "-subj",
        "/CN=test CA",
    )
    for name, usage, san in (
        ("server", "serverAuth", "subjectAltName=DNS:localhost,IP:127.0.0.1\n"),
        ("client", "clientAuth", ""),
    ):
        (directory / f"{name}.ext").write_text(
            "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
            f"extendedKeyUsage={usage}\nsubjectKeyIdentifier=hash\nauthorityKeyIdentifier=keyid\n{san}"
        )
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        signing = [
            "-CA",
            "ca.crt",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            f"{name}.ext",
        ]
        run("x509", "-req", "-in", f"{name}.csr", *signing, "-out", f"{name}.crt")
    return Certificates(
        ca_file=directory / "ca.crt",
        server_cert=directory / "server.crt",
        server_key=directory / "server.key",
        client_cert=directory / "client.crt",
        client_key=directory / "client.key",
    )


@dataclass
class Broker:
    """One mosquitto process and how to reach it."""

    directory: Path
    port: int
    config_file: Path
    executable: str
    tls: bool = False
    username: str | None = None
    password: str | None = None
    ca_file: Path | None = None
    client_cert: Path | None = None
    client_key: Path | None = None
    host: str = "127.0.0.1"
    process: subprocess.Popen[bytes] | None = field(default=None, repr=False)

    @property
    def url(self) -> str:
        """``mqtt://127.0.0.1:<port>`` or ``mqtts://localhost:<port>`` (no credentials)."""
        return f"mqtts://localhost:{self.port}" if self.tls else f"mqtt://{self.host}:{self.port}"

    @property
    def log_file(self) -> Path:
        return self.directory / "mosquitto.log"

    def log(self) -> str:
        """What the broker has logged so far."""
        return self.log_file.read_text(errors="replace") if self.log_file.exists() else ""

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the broker (again) on its port and wait until it accepts connections."""
        if self.process is not None and self.process.poll() is None:
            return
        with self.log_file.open("ab") as log:
            self.process = subprocess.Popen(
                [self.executable, "-c", str(self.config_file)], stdout=log, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"mosquitto exited with {self.process.returncode}:\n{self.log()}")
            with contextlib.suppress(OSError), socket.create_connection((self.host, self.port), timeout=0.5):
                return
            time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"mosquitto did not accept connections on port {self.port}:\n{self.log()}")

    def stop(self) -> None:
        """Stop the broker (its retained messages are lost)."""
        if self.process is None:
            return
        process, self.process = self.process, None
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=5)

    def client(self, **options: Any) -> aiomqtt.Client:
        """An ``aiomqtt.Client`` for this broker, with its credentials and CA (call inside a loop)."""
        settings: dict[str, Any] = {"username": self.username, "password": self.password}
        if self.tls:
            settings["tls_params"] = aiomqtt.TLSParameters(
                ca_certs=str(self.ca_file),
                certfile=str(self.client_cert) if self.client_cert else None,
                keyfile=str(self.client_key) if self.client_key else None,
            )
        settings.update(options)
        return aiomqtt.Client("localhost" if self.tls else self.host, self.port, **settings)


def start_broker(
    directory: Path, *, auth: bool = False, tls: bool = False, client_certs: bool = False
) -> Broker:
    """Write a config into ``directory`` and start mosquitto on a free port (skips the test when
    mosquitto, ``mosquitto_passwd`` for ``auth`` or ``openssl`` for ``tls`` is missing)."""
    executable = find_mosquitto()
    if executable is None:
        pytest.skip(SKIP_REASON)
    directory.mkdir(parents=True, exist_ok=True)
    lines = ["persistence false", "log_dest stderr", "log_type all", "log_timestamp true"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        lines.insert(0, "user root")  # else mosquitto drops to user "mosquitto", who cannot read our files
    extra: dict[str, Any] = {}
    listener: list[str] = []
    if auth:
        passwd = shutil.which("mosquitto_passwd")
        if passwd is None:
            pytest.skip("mosquitto_passwd not installed: cannot make a password file")
        password_file = directory / "passwords"
        make = [passwd, "-b", "-c", str(password_file), USERNAME, PASSWORD]
        subprocess.run(make, check=True, capture_output=True)
        listener += ["allow_anonymous false", f"password_file {password_file}"]
        extra.update(username=USERNAME, password=PASSWORD)
    else:
        listener.append("allow_anonymous true")
    if tls or client_certs:
        certs = make_certificates(directory / "certs")
        listener += [f"cafile {certs.ca_file}", f"certfile {certs.server_cert}"]
        listener.append(f"keyfile {certs.server_key}")
        listener.append(f"require_certificate {'true' if client_certs else 'false'}")
        extra.update(tls=True, ca_file=certs.ca_file)
        if client_certs:
            extra.update(client_cert=certs.client_cert, client_key=certs.client_key)
    last: Exception | None = None
    for _ in range(3):  # another process may take the free port before mosquitto binds it
        port = _free_port()
        config_file = directory / "mosquitto.conf"
        config_file.write_text("\n".join([*lines, f"listener {port} 127.0.0.1", *listener, ""]))
        broker = Broker(
            directory=directory, port=port, config_file=config_file, executable=executable, **extra
        )
        try:
            broker.start()
        except RuntimeError as exc:
            last = exc
            continue
        return broker
    raise RuntimeError(f"could not start mosquitto: {last}")


@contextlib.contextmanager
def broker_running(directory: Path, **variant: bool) -> Iterator[Broker]:
    """:func:`start_broker` as a context manager that stops the broker on leaving."""
    broker = start_broker(directory, **variant)
    try:
        yield broker
    finally:
        broker.stop()


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[Broker]:
    """A fresh anonymous broker on a free localhost port."""
    with broker_running(tmp_path / "mosquitto") as broker:
        yield broker


@pytest.fixture
def mosquitto_auth(tmp_path: Path) -> Iterator[Broker]:
    """A fresh broker that requires ``broker.username``/``broker.password``."""
    with broker_running(tmp_path / "mosquitto-auth", auth=True) as broker:
        yield broker


@pytest.fixture
def mosquitto_tls(tmp_path: Path) -> Iterator[Broker]:
    """A fresh TLS broker whose certificate is signed by ``broker.ca_file``."""
    with broker_running(tmp_path / "mosquitto-tls", tls=True) as broker:
        yield broker
