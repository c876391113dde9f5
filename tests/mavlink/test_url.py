"""Link URL parsing."""
from __future__ import annotations

import os

import pytest

from safetaxi.wire.mavlink.url import LinkUrl, parse_link_url


@pytest.mark.parametrize(
    "url, scheme, host, port, pym",
    [
        ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "udpin:0.0.0.0:14540"),
        ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "udpin:0.0.0.0:14540"),
        ("udpin://:14540", "udpin", "0.0.0.0", 14540, "udpin:0.0.0.0:14540"),
        ("udpout:127.0.0.1:14551", "udpout", "127.0.0.1", 14551, "udpout:127.0.0.1:14551"),
        ("udpout://localhost:14551", "udpout", "localhost", 14551, "udpout:localhost:14551"),
        ("udp://0.0.0.0:14550", "udpin", "0.0.0.0", 14550, "udpin:0.0.0.0:14550"),
        ("udp:127.0.0.1:14550", "udpin", "127.0.0.1", 14550, "udpin:127.0.0.1:14550"),
        ("tcp:192.168.1.5:5760", "tcp", "192.168.1.5", 5760, "tcp:192.168.1.5:5760"),
        ("tcp://sitl.local:5760", "tcp", "sitl.local", 5760, "tcp:sitl.local:5760"),
        ("tcpout://127.0.0.1:5760", "tcp", "127.0.0.1", 5760, "tcp:127.0.0.1:5760"),
        ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0", 5760, "tcpin:0.0.0.0:5760"),
        ("tcpin://:5760", "tcpin", "0.0.0.0", 5760, "tcpin:0.0.0.0:5760"),
        ("  UDPIN://127.0.0.1:0 ", "udpin", "127.0.0.1", 0, "udpin:127.0.0.1:0"),
    ],
)
def test_network_urls(url, scheme, host, port, pym):
    u = parse_link_url(url)
    assert (u.scheme, u.host, u.port, u.device, u.baud) == (scheme, host, port, None, None)
    assert u.to_pymavlink() == pym
    assert LinkUrl.parse(str(u)) == u  # str() is a canonical, re-parsable form


@pytest.mark.parametrize(
    "url, device, baud",
    [
        ("serial:/dev/ttyACM1:921600", "/dev/ttyACM1", 921600),
        ("serial:///dev/ttyACM1:921600", "/dev/ttyACM1", 921600),
        ("serial:///dev/ttyACM1?baud=921600", "/dev/ttyACM1", 921600),
        ("serial:/dev/serial/by-id/usb-Arduino_Uno:57600", "/dev/serial/by-id/usb-Arduino_Uno", 57600),
        ("serial:COM3:57600", "COM3", 57600),
    ],
)
def test_serial_urls(url, device, baud):
    u = parse_link_url(url)
    assert (u.scheme, u.host, u.port, u.device, u.baud) == ("serial", None, None, device, baud)
    assert u.to_pymavlink() == f"{device},{baud}"
    assert u.connection_kwargs() == {"device": device, "baud": baud}
    assert LinkUrl.parse(str(u)) == u


@pytest.mark.parametrize(
    "url, problem",
    [
        ("", "empty"),
        ("127.0.0.1:14550", "missing scheme"),
        ("/dev/ttyACM0", "missing scheme"),
        ("http://127.0.0.1:80", "unsupported scheme 'http'"),
        ("udpin://0.0.0.0", "missing port"),
        ("udpin://0.0.0.0:", "missing port"),
        ("udpin://0.0.0.0:abc", "port 'abc' is not a number"),
        ("udpin://0.0.0.0:70000", "port 70000 out of range 0..65535"),
        ("udpout://127.0.0.1:0", "port 0 out of range 1..65535"),
        ("udpout://:14550", "needs a destination host"),
        ("udpout://0.0.0.0:14550", "wildcard address"),
        ("tcp://[::1]:5760", "IPv6"),
        ("udpin://a:b:14550", "too many ':'"),
        ("udpin://bad_host!:14550", "invalid host"),
        ("udpin://0.0.0.0:14550?x=1", "no query"),
        ("udpin://0.0.0.0:14550/path", "unexpected '/'"),
        ("serial:/dev/ttyACM1", "missing baud rate"),
        ("serial:/dev/ttyACM1:fast", "missing baud rate"),
        ("serial:///dev/ttyACM1?baud=fast", "baud rate 'fast' is not a positive integer"),
        ("serial:///dev/ttyACM1?baud=0", "baud rate 0 out of range"),
        ("serial:///dev/ttyACM1?speed=57600", "unknown query parameter(s) speed"),
        ("serial:///dev/ttyACM1:57600?baud=57600", "baud rate given twice"),
        ("serial://dev/ttyACM1:57600", "must be an absolute path"),
        ("serial::57600", "missing serial device"),
    ],
)
def test_bad_urls_name_url_and_problem(url, problem):
    with pytest.raises(ValueError) as err:
        parse_link_url(url)
    text = str(err.value)
    assert repr(url) in text
    assert problem in text


def test_non_string_rejected():
    with pytest.raises(ValueError, match="not a string"):
        parse_link_url(14550)  # type: ignore[arg-type]


def test_udp_url_opens_real_pymavlink_sockets():
    rx = parse_link_url("udpin://127.0.0.1:0").open(source_system=1, source_component=191)
    try:
        port = rx.port.getsockname()[1]
        assert port > 0
        tx = parse_link_url(f"udpout:127.0.0.1:{port}").open(source_system=255, source_component=190)
        tx.close()
    finally:
        rx.close()


def test_serial_url_opens_a_pty():
    master, slave = os.openpty()
    try:
        conn = parse_link_url(f"serial:{os.ttyname(slave)}:57600").open()
        try:
            assert conn.baud == 57600
        finally:
            conn.close()
    finally:
        os.close(master)
        os.close(slave)


def test_a_udpin_link_owns_its_port_alone():
    """pymavlink's SO_REUSEADDR would let the kernel hand one port to two links at port 0 (seen:
    an FC emulator receiving another aircraft's companion); every link has its own, a port in
    use is refused, and a datagram still arrives."""
    links = [parse_link_url("udpin://127.0.0.1:0").open(source_system=1, source_component=1) for _ in range(800)]
    try:
        ports = [c.port.getsockname()[1] for c in links]
        assert len(set(ports)) == len(ports)
        with pytest.raises(OSError):
            parse_link_url(f"udpin://127.0.0.1:{ports[0]}").open()
        tx = parse_link_url(f"udpout:127.0.0.1:{ports[-1]}").open(source_system=255, source_component=190)
        try:
            tx.mav.heartbeat_send(6, 8, 0, 0, 0)
            m = links[-1].recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert m is not None and m.get_srcSystem() == 255
        finally:
            tx.close()
    finally:
        for c in links:
            c.close()
