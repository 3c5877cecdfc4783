"""Bad profiles and bad model folders, as a user meets them: the real commands (`companion check`,
`companion replay`, `companion run`) each give one `error:` line naming the file and what is
wrong, and a non-zero exit, never a traceback; `run` fails before it touches the network; and
nothing in a profile or a model file is ever run (a YAML Python tag, a pickle in place of the
weights: their payloads would create a marker file, which never appears).

Most cases run in this process (`companion.cli.main`, whose exit code and stderr are the
command's); a representative few run as their own processes, all at once.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from safetensors import safe_open
from safetensors.numpy import save_file

from companion.cli import main
from companion.profile import load_profile
from companion.sim import simulate
from companion.sim.tlogfile import write_tlog

ROOT = Path(__file__).resolve().parent.parent
F550 = str(ROOT / "airframes" / "f550-hexa.yaml")
BASE = str(ROOT / "airframes" / "qdrone-base.yaml")
SDP = ROOT / "models" / "sdp"
BASE_TEXT = Path(BASE).read_text(encoding="utf-8")
YAW_LOOP = ("  yaw: {K_c: 1.32, K_d: 0.98, K_eq: 20.0, T_p: 0.0224, T_1: 1.7, tau: 0.015,\n"
            "        inertia_kg_m2: 0.0148, assumed: true}\n")


def edited(old: str, new: str) -> str:
    assert old in BASE_TEXT, old
    return BASE_TEXT.replace(old, new, 1)


# --------------------------------------------------------------------------------------------
# The cases: each writes its bad input into a folder and says what the error line must say


@dataclass(frozen=True)
class Case:
    make: Callable[[Path], Path]  # folder → the bad profile (or model folder)
    says: str  # what the error line must contain, besides the file's name
    marker: bool = False  # the file carries a payload that would create folder / "MARKER"


def _text(text: str, name: str = "bad.yaml") -> Callable[[Path], Path]:
    def make(folder: Path) -> Path:
        p = folder / name
        p.write_text(text.replace("@MARKER@", str(folder / "MARKER")), encoding="utf-8")
        return p
    return make


def _binary(folder: Path) -> Path:
    p = folder / "binary.yaml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    return p


def _directory(folder: Path) -> Path:
    p = folder / "profile.yaml"
    p.mkdir()
    return p


PROFILES: dict[str, Case] = {
    "malformed YAML": Case(_text("name: [unclosed\nmass_kg: 1.0\n"), "not valid YAML"),
    "tab indent": Case(_text(edited("  altitude:", "\taltitude:")), "never with tabs"),
    "indent error": Case(_text(edited("  tilt:", "   tilt:")), "line 11: not valid YAML"),
    "wrong type": Case(_text(edited("mass_kg: 1.0", "mass_kg: [1.0]")),
                       "mass_kg: expected a number, got [1.0]"),
    "quoted number": Case(_text(edited("mass_kg: 1.0", 'mass_kg: "1.0"')),
                          "mass_kg: expected a number, got the string '1.0' (it is quoted"),
    "unknown key": Case(_text(edited("mass_kg: 1.0", "mass_kg: 1.0\ncolour: red")), "colour: unknown key"),
    "missing loop": Case(_text(edited(YAW_LOOP, "")), "loops.yaw: missing"),
    "negative mass": Case(_text(edited("mass_kg: 1.0", "mass_kg: -1.0")),
                          "mass_kg: expected a value in [0.01, 1000] kg, got -1"),
    "unstable loop": Case(_text(edited("K_c: 75.0, K_d: 13.0", "K_c: 750.0, K_d: 0.1")),
                          "loops.altitude: the identified loop with this PD controller is unstable"),
    "python tag": Case(_text("!!python/object/apply:os.mkdir ['@MARKER@']\n"), "refused, never run",
                       marker=True),
    "python tag in a value": Case(_text(edited("mass_kg: 1.0", "mass_kg: !!python/object/apply:os.mkdir "
                                               "['@MARKER@']")), "refused, never run", marker=True),
    "empty file": Case(_text(""), "(file): empty (no YAML in it)"),
    "only comments": Case(_text("# name: f550\n"), "(file): empty (no YAML in it)"),
    "a directory": Case(_directory, "(file): cannot read: Is a directory"),
    "binary file": Case(_binary, "(file): not UTF-8 text"),
    "no such file": Case(lambda folder: folder / "nowhere.yaml", "(file): cannot read: No such file"),
}


class _Payload:
    """Unpickling this creates ``path``: the proof that a pickle would run code."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (os.mkdir, (str(self.path),))


def _model(change: Callable[[Path], None]) -> Callable[[Path], Path]:
    def make(folder: Path) -> Path:
        m = folder / "model"
        shutil.copytree(SDP, m)
        change(m)
        return m
    return make


def _truncate(m: Path) -> None:
    w = m / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:5000])


def _edit_card(m: Path) -> None:
    card = json.loads((m / "model.json").read_text(encoding="utf-8"))
    card["decision"]["threshold"] = 0.5
    (m / "model.json").write_text(json.dumps(card, indent=1), encoding="utf-8")


def _change_tensor(m: Path) -> None:
    w = m / "weights.safetensors"
    with safe_open(str(w), framework="numpy") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
    tensors["out.bias"] = tensors["out.bias"] + 1.0  # a valid file, its card untouched
    save_file(tensors, str(w), metadata=meta)


def _pickle(m: Path) -> None:
    (m / "weights.safetensors").write_bytes(pickle.dumps(_Payload(m.parent / "MARKER")))


MODELS: dict[str, Case] = {
    "truncated weights": Case(_model(_truncate), "weights.safetensors: not a readable safetensors file"),
    "edited card": Case(_model(_edit_card), "model.json: the model card was edited"),
    "changed tensors": Case(_model(_change_tensor), "weights.safetensors: the weights were changed after "
                                                    "the card was written"),
    "pickle as weights": Case(_model(_pickle), "weights.safetensors: not a readable safetensors file",
                              marker=True),
    "missing card": Case(_model(lambda m: (m / "model.json").unlink()),
                         "model.json: cannot read the model card"),
    "card not JSON": Case(_model(lambda m: (m / "model.json").write_text("{threshold: 0.5")),
                          "model.json: not valid UTF-8 JSON"),
    "missing weights": Case(_model(lambda m: (m / "weights.safetensors").unlink()),
                            "weights.safetensors: missing"),
    "no such folder": Case(lambda folder: folder / "nowhere", "no such model folder"),
    # a good model, run against another TID base than the one it was trained in
    "another TID base": Case(lambda folder: SDP, "trained for another TID: base profile 'f550-hexa'"),
}


# --------------------------------------------------------------------------------------------
# Running the commands


@pytest.fixture(scope="module")
def tlog(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A few seconds of simulated hover on the F550."""
    out = tmp_path_factory.mktemp("bad-input") / "hover.tlog"
    write_tlog(simulate(load_profile(F550), "hover", 1, duration_s=3.0), out)
    return str(out)


@pytest.fixture(autouse=True)
def plain_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """No HANDOVER_* or systemd variable changes an option's default."""
    for k in list(os.environ):
        if k.startswith("HANDOVER_") or k in ("STATE_DIRECTORY", "RUNTIME_DIRECTORY", "NOTIFY_SOCKET"):
            monkeypatch.delenv(k)


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """`companion run` must fail while loading: reaching the service's run is a failure."""
    import companion.service

    async def reached(*_: object) -> int:
        raise AssertionError("companion run got past loading its inputs to the network")

    monkeypatch.setattr(companion.service, "run_until_signal", reached)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def argv(command: str, log: str, folder: Path, *, airframe: str = F550, base: str = BASE,
         model: str = str(SDP)) -> list[str]:
    if command == "check":
        return ["check", airframe]
    if command == "replay":
        return ["replay", log, "--airframe", airframe, "--base", base, "--model", model]
    return ["run", "--connection", f"udpin:127.0.0.1:{free_udp_port()}", "--airframe", airframe,
            "--base", base, "--model", model, "--events-dir", str(folder / "events")]


def assert_one_error_line(code: int, out: str, err: str, command: str, names: str, says: str) -> None:
    """The command failed with one line that names ``names`` and says ``says``."""
    assert "Traceback" not in err and "Traceback" not in out
    if command == "check":  # check prints its verdict per file: OK or FAIL
        assert code == 1
        assert err == ""
        lines = out.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"FAIL {names}: "), out
        line = lines[0]
    else:
        assert code == 2
        assert out == ""
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), err
        line = lines[0]
    assert names in line, line
    assert says in line, line


@pytest.mark.usefixtures("no_network")
@pytest.mark.parametrize("command", ["check", "replay", "replay --base", "run"])
@pytest.mark.parametrize("case", list(PROFILES))
def test_a_bad_profile_is_one_error_line(case: str, command: str, tlog: str, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    c = PROFILES[case]
    bad = str(c.make(tmp_path))
    words = argv(command.split()[0], tlog, tmp_path,
                 **({"base": bad} if command.endswith("--base") else {"airframe": bad}))
    code = main(words)
    got = capsys.readouterr()
    assert_one_error_line(code, got.out, got.err, command.split()[0], bad, c.says)
    assert not (tmp_path / "MARKER").exists()  # the YAML payload never ran
    assert not (tmp_path / "events").exists()  # run stopped before it set anything up


@pytest.mark.usefixtures("no_network")
@pytest.mark.parametrize("command", ["replay", "run"])
@pytest.mark.parametrize("case", list(MODELS))
def test_a_bad_model_folder_is_one_error_line(case: str, command: str, tlog: str, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    c = MODELS[case]
    folder = str(c.make(tmp_path))
    base = F550 if case == "another TID base" else BASE
    code = main(argv(command, tlog, tmp_path, model=folder, base=base))
    got = capsys.readouterr()
    assert_one_error_line(code, got.out, got.err, command, folder, c.says)
    assert not (tmp_path / "MARKER").exists()  # the pickle never ran
    assert not (tmp_path / "events").exists()


def test_the_payloads_are_live(tmp_path: Path) -> None:
    """What makes the marker checks above mean something: loaded the unsafe way, each payload
    does create its marker."""
    yaml.unsafe_load(PROFILES["python tag"].make(tmp_path).read_text(encoding="utf-8"))
    assert (tmp_path / "MARKER").is_dir()
    (tmp_path / "MARKER").rmdir()
    model = MODELS["pickle as weights"].make(tmp_path)
    pickle.loads((model / "weights.safetensors").read_bytes())
    assert (tmp_path / "MARKER").is_dir()


# --------------------------------------------------------------------------------------------
# A representative few as their own processes, as from a shell


SUBPROCESS = [
    ("check", "profile", "python tag"),
    ("replay", "profile", "tab indent"),
    ("run", "profile", "unstable loop"),
    ("run", "profile", "binary file"),
    ("replay", "model", "truncated weights"),
    ("run", "model", "pickle as weights"),
    ("run", "model", "another TID base"),
    ("run", "model", "edited card"),
]


@dataclass(frozen=True)
class Done:
    code: int
    out: str
    err: str
    names: str
    says: str
    folder: Path


@pytest.fixture(scope="module")
def processes(tlog: str,
              tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[tuple[str, str, str], Done]]:
    """Every SUBPROCESS case started at once, then waited for (each takes a second or two)."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("HANDOVER_") and k not in ("STATE_DIRECTORY", "RUNTIME_DIRECTORY")}
    started = []
    for key in SUBPROCESS:
        command, kind, case = key
        folder = tmp_path_factory.mktemp("proc")
        c = (PROFILES if kind == "profile" else MODELS)[case]
        bad = str(c.make(folder))
        if kind == "profile":
            words = argv(command, tlog, folder, airframe=bad)
        else:
            words = argv(command, tlog, folder, model=bad, base=F550 if case == "another TID base" else BASE)
        p = subprocess.Popen([sys.executable, "-m", "companion.cli", *words], cwd=ROOT, env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        started.append((key, p, bad, c.says, folder))
    results: dict[tuple[str, str, str], Done] = {}
    try:
        for key, p, bad, says, folder in started:
            out, err = p.communicate(timeout=60)  # a run that reached the network would not stop
            results[key] = Done(p.returncode, out, err, bad, says, folder)
        yield results
    finally:
        for _, p, *_ in started:
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.parametrize("key", SUBPROCESS, ids=[" ".join(k) for k in SUBPROCESS])
def test_the_real_command_fails_with_one_error_line(key: tuple[str, str, str],
                                                    processes: dict[tuple[str, str, str], Done]) -> None:
    d = processes[key]
    assert_one_error_line(d.code, d.out, d.err, key[0], d.names, d.says)
    assert not (d.folder / "MARKER").exists()
    assert not (d.folder / "events").exists()
