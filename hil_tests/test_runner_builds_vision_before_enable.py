"""Both runners build the loop's vision — whose numba kernels compile or load then (seconds with a cold
cache) — before the drives are enabled: no kernel compiles in a control cycle while enabled drives
wait for commands (a heartbeat timeout otherwise)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from jointfree.control import runner
from jointfree.control.runner import SimConfig, load_setup, run_servo, run_sim
from jointfree.drivers import canopen_bank
from jointfree.vision import edge_tracker as et

REPO = Path(__file__).resolve().parents[1]
REAL_EDS = REPO.parent / "shared" / "data" / "real" / "eds"


@pytest.fixture()
def order(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """What happened, in order: "vision" when the loop's vision was built, "enable" when the bank
    enabled the drives (with whether every tracker kernel was compiled by then)."""
    events: list[str] = []

    class RecordingVision(runner.RenderedLegVision):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            events.append("vision")

    real_enable = canopen_bank.CanopenBank.enable

    def enable(self: Any, *args: Any, **kwargs: Any) -> None:
        ready = all(et._kernel(name).signatures for name in et.KERNEL_NAMES)
        events.append("enable" + ("" if ready else " (kernels not compiled)"))
        real_enable(self, *args, **kwargs)

    monkeypatch.setattr(runner, "RenderedLegVision", RecordingVision)
    monkeypatch.setattr(canopen_bank.CanopenBank, "enable", enable)
    return events


def test_run_sim_builds_the_rendered_leg_vision_before_enabling_the_drives(
    tmp_path: Path, order: list[str]
) -> None:
    out = run_sim(SimConfig(law="leg-edge", camera="rendered", duration_s=0.1), session_dir=tmp_path / "s")
    assert out.summary["cycles"] >= 3 and out.summary["stop_reason"] == "duration"
    assert order == ["vision", "enable"]


class _BankBuilt(Exception):
    """Raised by the stand-in bank: the test only needs to know what was built before it."""


def test_run_servo_builds_the_leg_vision_before_the_bank(
    tmp_path: Path, order: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    if not REAL_EDS.is_dir():
        pytest.skip(f"real vendor dictionaries {REAL_EDS} not found")
    text = (REPO / "configs" / "setups" / "hexapod_epos4_can0.toml").read_text()
    assert 'law = "pose"' in text
    cfg = tmp_path / "leg_edge.toml"
    cfg.write_text(text.replace('law = "pose"', 'law = "leg-edge"', 1))
    setup = load_setup(str(cfg), eds_dirs=[str(REAL_EDS)])
    assert setup.law_name == "leg-edge"

    def no_bank(*_args: Any, **_kwargs: Any) -> Any:
        order.append("bank")
        raise _BankBuilt

    monkeypatch.setattr(canopen_bank, "CanopenBank", no_bank)
    with pytest.raises(_BankBuilt):
        run_servo(setup, camera=object(), clock=object())
    assert order == ["vision", "bank"]
