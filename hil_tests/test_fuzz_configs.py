"""Bad input, fuzzed with hypothesis: robot, simulator, bus/setup and drive configs, EDS files, diagnosis
CSVs, session folders. Each input gives a clear error that names what is wrong (a JointfreeError) or a
valid result — never another exception, and never motion: the simulator's validation (prepare_sim)
builds no world, opens no bus.

The number of cases tried per input kind is printed at the end (``pytest -s``) for the README."""

from __future__ import annotations

import math
import random
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jointfree.config import configs_dir
from jointfree.control.runner import FaultSpec, SimConfig, load_setup, prepare_sim
from jointfree.control.session import read_session
from jointfree.errors import JointfreeError

CASES: Counter[str] = Counter()
FUZZ = settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module", autouse=True)
def _report_counts() -> Iterator[None]:
    yield
    print("\nfuzz cases per input kind: " + ", ".join(f"{k}={v}" for k, v in sorted(CASES.items())))


def _tmp(text: str | bytes, suffix: str) -> Path:
    d = Path(tempfile.mkdtemp(prefix="jf-fuzz-"))
    p = d / f"input{suffix}"
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8", errors="surrogatepass")
    return p


VALUES = st.one_of(
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.sampled_from(
        ["nan", "inf", "-inf", "true", '"x"', "[]", "[1, 2]", "[[1,2,3]]", "{}", '""', "-0.0", "1e400"]
    ),
    st.text(max_size=12).map(lambda s: '"' + s.replace("\\", "").replace('"', "") + '"'),
)


def _mutate(text: str, data: st.DataObject) -> str:
    """One to three edits of a TOML text: a value replaced, a line deleted, an unknown key added,
    the file cut short, or garbage inserted."""
    lines = text.splitlines()
    for _ in range(data.draw(st.integers(1, 3))):
        kind = data.draw(st.sampled_from(["value", "delete", "unknown", "truncate", "garbage"]))
        assignments = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
        if kind == "value" and assignments:
            i = data.draw(st.sampled_from(assignments))
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {data.draw(VALUES)}"
        elif kind == "delete" and lines:
            del lines[data.draw(st.integers(0, len(lines) - 1))]
        elif kind == "unknown":
            lines.insert(
                data.draw(st.integers(0, len(lines))),
                f"{data.draw(st.sampled_from(['extra', 'typo_key', 'lenght']))} = 1",
            )
        elif kind == "truncate" and lines:
            lines = lines[: data.draw(st.integers(0, len(lines)))]
        else:
            lines.insert(data.draw(st.integers(0, len(lines))), data.draw(st.text(max_size=20)))
    return "\n".join(lines) + "\n"


def _expect_clear_error_or_value(fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
    try:
        return fn(*args, **kw)
    except JointfreeError as exc:
        assert str(exc).strip(), "an error must say what is wrong"
        return None


@FUZZ
@given(data=st.data())
def test_fuzz_robot_configs(data: st.DataObject) -> None:
    from jointfree.robots import load_robot

    name = data.draw(st.sampled_from(["gough_stewart", "par4", "five_bar", "prrrp"]))
    text = (configs_dir() / "robots" / f"{name}.toml").read_text()
    CASES["robot config"] += 1
    _expect_clear_error_or_value(load_robot, _tmp(_mutate(text, data), ".toml"))


INJECT = st.one_of(
    st.builds(lambda k, t, a: f"{k}@{t}{a}", st.sampled_from(["camera-stall", "drive-fault", "emcy", "can-loss", "can-delay", "bus-off", "tracking-lost", "nan-features", "heartbeat-loss", "boom", ""]),
              st.sampled_from(["0", "1.5", "-1", "nan", "x", "1e9", ""]), st.sampled_from(["", ":1", ":0", ":7", ":pattern", ":-3", ":150", ":50", ":abc"])),
    st.text(max_size=15),
)  # fmt: skip
POSE_TEXT = st.one_of(
    st.none(),
    st.text(max_size=20),
    st.lists(st.floats(-1, 1), min_size=0, max_size=7).map(lambda v: ",".join(map(str, v))),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    robot=st.sampled_from(["gough_stewart", "five_bar", "par4", "prrrp", "nope", "/tmp/none.toml"]),
    law=st.sampled_from(["pose", "leg-direction", "leg-edge", "line", "magic"]),
    start=POSE_TEXT,
    target=POSE_TEXT,
    gain=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
    adaptive=st.one_of(st.none(), st.text(max_size=12), st.just("8,0.8,200")),
    camera=st.sampled_from(["geometric", "rendered", "thermal"]),
    noise=st.floats(-1, 5),
    fps=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
    inject=st.lists(INJECT, max_size=3),
    limits=st.dictionaries(st.sampled_from(["max_joint_velocity", "joint_margin", "cond_slow", "cond_stop", "bogus"]), st.one_of(st.floats(-1, 1e5), st.text(max_size=3)), max_size=3),
)  # fmt: skip
def test_fuzz_simulator_options(
    robot: str, law: str, start: Any, target: Any, gain: Any, adaptive: Any, camera: str, noise: float, fps: Any,
    inject: list[str], limits: dict[str, Any],
) -> None:  # fmt: skip
    CASES["simulator options"] += 1
    try:
        specs = [FaultSpec.parse(s) for s in inject]
    except JointfreeError as exc:
        assert "--inject" in str(exc)
        return
    cfg = SimConfig(robot=robot, law=law, start=start, target=target, gain=gain, adaptive=adaptive, camera=camera, noise_px=noise, fps=fps, inject=specs, limits=limits)  # fmt: skip
    prepared = _expect_clear_error_or_value(prepare_sim, cfg)
    if prepared is not None:  # valid: then the numbers in it are sane, and still nothing was built
        assert prepared.period > 0 and math.isfinite(prepared.period)


def _setup_text() -> str:
    return (configs_dir() / "setups" / "hexapod_epos4_can0.toml").read_text()


@FUZZ
@given(data=st.data())
def test_fuzz_bus_and_setup_configs(data: st.DataObject, real_data_dir: Path) -> None:
    CASES["bus/setup config"] += 1
    text = _mutate(_setup_text(), data)
    _expect_clear_error_or_value(load_setup, str(_tmp(text, ".toml")), eds_dirs=[str(real_data_dir / "eds")])


@FUZZ
@given(data=st.data())
def test_fuzz_drive_configs(data: st.DataObject, real_data_dir: Path) -> None:
    from jointfree.drivers.canopen_bank import load_drive_type

    CASES["drive config"] += 1
    name = data.draw(
        st.sampled_from(["jointfree_sim", "maxon_epos4_50_15", "nanotec_c5e", "ros2_cia402_slave"])
    )
    text = (configs_dir() / "drives" / f"{name}.toml").read_text()
    path = _tmp(_mutate(text, data), ".toml")
    _expect_clear_error_or_value(
        load_drive_type, path, eds_dirs=[configs_dir() / "eds", real_data_dir / "eds"]
    )


@FUZZ
@given(data=st.data())
def test_fuzz_eds_files(data: st.DataObject, real_data_dir: Path) -> None:
    from jointfree.drivers.canopen_bank import check_velocity_dictionary, load_object_dictionary

    CASES["EDS/DCF file"] += 1
    src = data.draw(st.sampled_from([configs_dir() / "eds" / "jointfree_cia402_velocity.eds", real_data_dir / "eds" / "prbt_0_1.dcf", real_data_dir / "eds" / "nanotec_c5e_2_09.eds"]))  # fmt: skip
    lines = src.read_text(errors="replace").splitlines()
    rnd = random.Random(data.draw(st.integers(0, 2**32 - 1)))
    for _ in range(data.draw(st.integers(1, 6))):
        i = rnd.randrange(len(lines))
        op = rnd.choice(["drop", "garble", "dup", "section"])
        if op == "drop":
            del lines[i]
        elif op == "garble":
            lines[i] = (
                lines[i].split("=")[0]
                + "="
                + rnd.choice(["", "0x", "zz", "-1", "0xFFFFFFFFFFFF", "1.5", "$NODEID+", "\x00"])
            )
        elif op == "dup":
            lines.insert(i, lines[i])
        else:
            lines.insert(i, f"[{rnd.choice(['6040', '60FF', '1A00sub9', 'XYZ', ''])}]")
    path = _tmp("\n".join(lines), src.suffix)

    def load() -> None:
        od = load_object_dictionary(path, 1)
        check_velocity_dictionary(od, 1, str(path))

    _expect_clear_error_or_value(load)


CSV_CELL = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "x", " ", "1,2", "nan", "-"]),
    st.integers(-5, 5).map(str),
)


@settings(max_examples=50, deadline=None, derandomize=True)
@given(
    header=st.lists(st.sampled_from(["t", "qdot_cmd_1", "qdot_cmd_2", "qdot_cmd_3", "x", "y", "z", "rx", "ry", "rz", "qdot_cmd_5", "extra", "t"]), min_size=0, max_size=12),
    rows=st.lists(st.lists(CSV_CELL, min_size=0, max_size=12), max_size=12),
    robot=st.sampled_from(["gough_stewart", "five_bar"]),
)  # fmt: skip
def test_fuzz_diagnosis_csvs(header: list[str], rows: list[list[str]], robot: str) -> None:
    from jointfree.control.diagnosis.csv_input import read_diagnosis_csv

    CASES["diagnosis CSV"] += 1
    text = "\n".join([",".join(header), *(",".join(r) for r in rows)]) + "\n"
    _expect_clear_error_or_value(read_diagnosis_csv, _tmp(text, ".csv"))


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    lines=st.lists(st.one_of(st.just('{"t": 0.1, "qdot_cmd": [0.0]}'), st.just('{"t": 0.0}'), st.text(max_size=30), st.just("[1,2]"), st.just('{"t": "x"}')), max_size=6),
    config=st.one_of(st.just("kind = 'sim'\n"), st.text(max_size=20)),
    summary=st.one_of(st.none(), st.just("{}"), st.text(max_size=10)),
)  # fmt: skip
def test_fuzz_session_folders(lines: list[str], config: str, summary: str | None) -> None:
    CASES["session folder"] += 1
    d = Path(tempfile.mkdtemp(prefix="jf-fuzz-session-"))
    (d / "config.toml").write_text(config)
    (d / "cycles.jsonl").write_text("\n".join(lines))
    if summary is not None:
        (d / "summary.json").write_text(summary)
    s = _expect_clear_error_or_value(read_session, d)
    if s is not None:
        from jointfree.cli.report import session_summary

        _expect_clear_error_or_value(session_summary, s)
