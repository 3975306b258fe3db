"""AxisScaling converts joint SI velocity to drive units and back exactly as its formula says, refuses
what a drive cannot take, and reads its config (drive-type defaults, per-axis overrides) strictly."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from jointfree.config import Section
from jointfree.drivers.axis import INT16_RANGE, AxisScaling
from jointfree.errors import ConfigError, DriveFault


def test_prismatic_rpm_with_gear_and_sign() -> None:
    a = AxisScaling(sign=-1, gear_ratio=26.0, lead_m=0.005, unit="rpm")
    # 1 mm/s → 0.2 screw rev/s → 5.2 motor rev/s → 312 rpm, negative mounting
    assert a.joint_to_drive(0.001) == -312
    assert a.drive_to_joint(-312) == pytest.approx(0.001)
    assert a.joint_unit == "m/s" and a.prismatic


def test_revolute_tenth_rpm_and_counts() -> None:
    r = AxisScaling(gear_ratio=100.0, unit="0.1rpm")
    assert r.joint_to_drive(2 * math.pi / 60) == 1000  # 1 rpm at the output = 100 rpm motor = 1000 × 0.1 rpm
    c = AxisScaling(unit="counts/s", counts_per_rev=4096)
    assert c.joint_to_drive(2 * math.pi) == 4096
    assert c.quantum_si == pytest.approx(2 * math.pi / 4096)


@given(st.floats(min_value=-0.5, max_value=0.5, allow_nan=False))
def test_round_trip_within_half_a_unit(v: float) -> None:
    a = AxisScaling(sign=-1, gear_ratio=7.5, lead_m=0.004, unit="rpm")
    assert abs(a.drive_to_joint(a.joint_to_drive(v)) - v) <= 0.5 * a.quantum_si + 1e-15


def test_refusals() -> None:
    a = AxisScaling(lead_m=0.005, unit="rpm", raw_range=INT16_RANGE)
    for bad in (math.nan, math.inf, 10.0):  # 10 m/s = 120000 rpm > int16
        with pytest.raises(DriveFault):
            a.joint_to_drive(bad)
    assert a.max_joint_si == pytest.approx(32767 * 0.005 / 60)
    with pytest.raises(ConfigError, match="sign"):
        AxisScaling(sign=2)
    with pytest.raises(ConfigError, match="counts_per_rev"):
        AxisScaling(unit="counts/s")
    with pytest.raises(ConfigError, match="unit"):
        AxisScaling(unit="furlongs")


def _sec(d: dict[str, object]) -> Section:
    return Section(d, source="test.toml", path="drives.axis[0]")


def test_from_section_defaults_and_overrides() -> None:
    base = AxisScaling(gear_ratio=26.0, lead_m=0.005, unit="rpm")
    a = AxisScaling.from_section(_sec({"sign": -1}), defaults=base)
    assert (a.sign, a.gear_ratio, a.lead_m, a.unit) == (-1, 26.0, 0.005, "rpm")
    r = AxisScaling.from_section(_sec({"joint": "revolute", "gear_ratio": 50}), defaults=base)
    assert r.lead_m is None and r.gear_ratio == 50.0
    p = AxisScaling.from_section(_sec({"lead_m": 0.01}))
    assert p.prismatic
    with pytest.raises(ConfigError, match=r"drives.axis\[0\].lead_m"):
        AxisScaling.from_section(_sec({"joint": "prismatic"}))
    with pytest.raises(ConfigError, match="sign"):
        AxisScaling.from_section(_sec({"sign": 0}))
    with pytest.raises(ConfigError, match="velocity_unit"):
        AxisScaling.from_section(_sec({"velocity_unit": "rad/s"}))


REAL_EDS = (
    __import__("pathlib").Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "eds"
)


def test_shipped_drive_types_load() -> None:
    from jointfree.drivers.canopen_bank import load_drive_type

    sim = load_drive_type("jointfree_sim")
    assert sim.eds.name == "jointfree_cia402_velocity.eds" and sim.scaling.lead_m == 0.005
    if REAL_EDS.is_dir():
        maxon = load_drive_type("maxon_epos4_50_15", eds_dirs=[REAL_EDS])
        assert maxon.scaling.gear_ratio == 26.0 and maxon.max_velocity_si == 0.01
    with pytest.raises(ConfigError, match="--eds-dir"):
        load_drive_type("maxon_epos4_50_15", eds_dirs=[])


def test_axes_from_a_drives_table(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from jointfree.config import load_toml
    from jointfree.drivers.canopen_bank import axes_from_section

    path = tmp_path / "robot.toml"
    path.write_text(
        '[drives]\nbus = "canopen"\ntype = "jointfree_sim"\n'
        '[[drives.axis]]\nnode = 3\nsign = -1\n[[drives.axis]]\nnode = 4\nlead_m = 0.01\nname = "leg 2"\n'
    )
    sec = load_toml(path).section("drives")
    sec.string("bus")
    axes = axes_from_section(sec)
    sec.finish()
    assert [(a.node_id, a.scaling.sign, a.scaling.lead_m, a.label) for a in axes] == [
        (3, -1, 0.005, "node 3"),
        (4, 1, 0.01, "leg 2"),
    ]
    dup = tmp_path / "dup.toml"
    dup.write_text('[drives]\ntype = "jointfree_sim"\nnode_ids = [1, 2, 1]\n')
    with pytest.raises(ConfigError, match="node id 1 used twice"):
        axes_from_section(load_toml(dup).section("drives"))
    typo = tmp_path / "typo.toml"
    typo.write_text('[drives]\ntype = "jointfree_sim"\n[[drives.axis]]\nnode = 1\nsing = -1\n')
    with pytest.raises(ConfigError, match=r"drives.axis\[0\].sing"):
        axes_from_section(load_toml(typo).section("drives"))
