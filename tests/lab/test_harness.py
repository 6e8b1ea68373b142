"""The test and lab harness's helpers (lab.harness)."""

import socket
import sys

import pytest

from lab.harness import udp_port_bound


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/udp")
def test_a_bound_udp_port_is_seen_without_binding_it():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        assert udp_port_bound(port) is True
    finally:
        s.close()
    assert udp_port_bound(port) is False


def test_an_unreadable_socket_table_says_unknown(tmp_path):
    assert udp_port_bound(9, proc_net=str(tmp_path / "missing")) is None
