"""The [autopilot] table, the backend factory and ``companion run --autopilot``."""

from __future__ import annotations

import typing

import pytest

from companion.autopilot.dds.backend import DdsAutopilot
from companion.autopilot.factory import MavlinkSigning, make_autopilot
from companion.autopilot.interface import (
    DDS_DEFAULT,
    DDS_RELEASES,
    NAV_STATE_OFFBOARD,
    PX4_VERSIONS,
    AutopilotConfig,
    dds_release,
    nav_state_of_custom_mode,
)
from companion.autopilot.mavlink_link import AutopilotLink, LinkConfig, SignedAutopilotLink
from companion.cli import build_parser, run_config
from companion.core.errors import ConfigError
from companion.io.clock import RealtimeClock
from companion.service.config import service_config_from_mapping
from sitl.cli import build_parser as sitl_parser


def config_error(data: dict) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        service_config_from_mapping(data)
    return info.value


def test_defaults_are_mavlink_on_px4_1_13():
    cfg = service_config_from_mapping({})
    assert cfg.autopilot.px4_version == "auto" and cfg.autopilot.release == "1.13"
    assert AutopilotConfig(backend="px4-dds").release == "1.16"


@pytest.mark.parametrize("version", DDS_RELEASES)
def test_mavlink_refused_on_px4_1_15_and_later(version):
    exc = config_error({"autopilot": {"backend": "mavlink", "px4_version": version}})
    assert exc.field == "autopilot.backend"
    assert "SET_ACTUATOR_CONTROL_TARGET" in str(exc) and "px4-dds" in str(exc)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"backend": "ros"}, "autopilot.backend"),
        ({"px4_version": "1.14"}, "autopilot.px4_version"),
        ({"backend": "px4-dds", "px4_version": "1.13"}, "autopilot.px4_version"),
        ({"backend": "px4-dds", "domain_id": 300}, "autopilot.domain_id"),
        ({"backend": "px4-dds", "namespace": "1uav"}, "autopilot.namespace"),
        ({"link_timeout": 0.0}, "autopilot.link_timeout"),
        ({"forward_mocap_rate": 0.0}, "autopilot.forward_mocap_rate"),
        ({"forward_mocap_rate": 1000.0}, "autopilot.forward_mocap_rate"),
        ({"mocap_position_std": -0.01}, "autopilot.mocap_position_std"),
        ({"colour": "red"}, "autopilot.colour"),
    ],
)
def test_bad_values_name_the_key(table, key):
    exc = config_error({"autopilot": table})
    assert exc.field == key
    assert "\n" not in str(exc)


def test_factory_picks_the_backend():
    clock, link = RealtimeClock(), LinkConfig()
    assert type(make_autopilot(AutopilotConfig(), link, clock)) is AutopilotLink
    signed = make_autopilot(AutopilotConfig(), link, clock, signing=MavlinkSigning(b"k" * 32, 3))
    assert isinstance(signed, SignedAutopilotLink) and signed.signing_link_id == 3
    dds = make_autopilot(AutopilotConfig(backend="px4-dds", px4_version="1.15"), link, clock)
    assert isinstance(dds, DdsAutopilot) and dds.reads_late and dds.transport is None
    assert "1.15" in dds.endpoint


def test_run_flags_select_the_dds_backend():
    args = build_parser().parse_args(
        ["run", "--autopilot", "px4-dds", "--px4-version", "1.15", "--dds-domain-id", "7",
         "--dds-namespace", "uav1"]
    )  # fmt: skip
    cfg = run_config(args)
    a = cfg.autopilot
    assert (a.backend, a.release, a.domain_id, a.namespace) == ("px4-dds", "1.15", 7, "uav1")
    with pytest.raises(ConfigError) as info:
        run_config(build_parser().parse_args(["run", "--px4-version", "1.16"]))
    assert info.value.field == "autopilot.backend"


@pytest.mark.parametrize("release", DDS_RELEASES)
def test_every_dds_release_is_a_px4_version_of_the_table_and_of_each_command(release):
    assert typing.get_args(typing.get_type_hints(AutopilotConfig)["px4_version"]) == PX4_VERSIONS
    cfg = service_config_from_mapping({"autopilot": {"backend": "px4-dds", "px4_version": release}})
    assert cfg.autopilot.release == release
    run = run_config(build_parser().parse_args(["run", "--autopilot", "px4-dds", "--px4-version",
                                                release]))  # fmt: skip
    assert run.autopilot.release == release
    sitl = sitl_parser().parse_args(["serve", "--interface", "px4-dds", "--px4-version", release])
    assert dds_release(sitl.px4_version, "--px4-version") == release
    experiment = build_parser().parse_args(["experiment", "--autopilot", "px4-dds",
                                            "--px4-version", release])  # fmt: skip
    assert experiment.px4_version == release


def test_a_dds_release_without_definitions_names_the_flag():
    with pytest.raises(ConfigError, match="px4-dds speaks PX4 1.15, 1.16, 1.17, not 1.18") as info:
        dds_release("1.18", "--px4-version")
    assert info.value.field == "--px4-version"
    assert dds_release(None, "--px4-version") == DDS_DEFAULT


def test_nav_state_of_px4_custom_modes():
    assert nav_state_of_custom_mode(6 << 16) == NAV_STATE_OFFBOARD
    assert nav_state_of_custom_mode(3 << 16) == 2  # POSCTL
    assert nav_state_of_custom_mode(4 << 16 | 6 << 24) == 18  # AUTO.LAND
    assert nav_state_of_custom_mode(4 << 16 | 8 << 24) == 19  # AUTO.FOLLOW_TARGET
    assert nav_state_of_custom_mode(99 << 16) == -1


def test_both_backends_have_every_member_of_the_interface():
    from companion.autopilot.interface import Autopilot

    members = {name for name in dir(Autopilot) if not name.startswith("_") or name in ()} | set(
        Autopilot.__annotations__
    )
    members -= set(dir(object)) | {"_is_protocol", "_is_runtime_protocol"}
    clock, link = RealtimeClock(), LinkConfig()
    for backend in (
        make_autopilot(AutopilotConfig(), link, clock),
        make_autopilot(AutopilotConfig(backend="px4-dds"), link, clock),
    ):
        missing = {m for m in members if not hasattr(backend, m)}
        assert not missing, f"{type(backend).__name__} lacks {sorted(missing)}"
        assert callable(backend.send_motors) and callable(backend.request)
