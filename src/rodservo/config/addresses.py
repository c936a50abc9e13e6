"""Robot controller addresses (``robot.arms[].host``, ``--arm-host NAME=IP``).

An address is an IPv4 or IPv6 literal, or a host name that resolves. Refused, each in one line
naming the arm: an empty address, the unspecified addresses (0.0.0.0, ::: "any", not a
controller), broadcast and multicast addresses, a port (``host:port``: RTDE's ports are fixed),
a URL, spaces, and names that are not host names (RFC 1123). `host_problem` checks the
spelling only and runs for every driver (a typo in the lab file is a typo in a dry run too).

`rodservo.config.controllers.check_arm_addresses` runs for the drivers that talk to a network (the
config block's class sets ``connects_to_hosts``: the `ur5` driver): each name is resolved, bounded in time (a lookup may
hang without a network; it runs in a daemon thread joined with a timeout), and two arms whose
addresses overlap (the same controller would receive both arms' commands) are refused. Addresses
are compared as parsed IPs: an IPv4-mapped IPv6 address (``::ffff:127.0.0.2``) is the IPv4
address it maps, and names are compared by what they resolve to. The same canonical addresses
name the arms' locks (`rodservo.drivers.ownership`: one process per controller).
"""
from __future__ import annotations

import ipaddress
import re
import socket
import threading

# `check_arm_addresses`, which reads a whole `Config`, lives above the schema (which imports this
# module): rodservo.config.controllers.

RTDE_PORT = 30004
_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def canonical_ip(ip):
    """One spelling per controller: an IPv4-mapped IPv6 address (``::ffff:127.0.0.2``,
    ``::ffff:7f00:2``) is its IPv4 address; every other address is itself."""
    mapped = getattr(ip, "ipv4_mapped", None)
    return mapped if mapped is not None else ip


def parse_ip(host: str):
    """The `ipaddress` object of an IP literal (IPv6 scope ids allowed; an IPv4-mapped IPv6
    address as its IPv4 address, `canonical_ip`), or None for a name."""
    try:
        return canonical_ip(ipaddress.ip_address(host))
    except ValueError:
        return None


def host_problem(host: str) -> str | None:
    """What is wrong with the spelling of a controller address (None: a literal or a host name)."""
    if not isinstance(host, str) or not host.strip():
        return "empty; expected the controller's IP address or host name"
    if any(ch.isspace() for ch in host):
        return "contains a space; expected an IP address or a host name"
    if "://" in host or "/" in host:
        return "is a URL or a path; expected the IP address or host name only"
    ip = parse_ip(host)
    if ip is not None:
        if ip.is_unspecified:
            return "is the unspecified address (any interface), not a controller"
        if ip.is_multicast or (ip.version == 4 and ip == ipaddress.IPv4Address("255.255.255.255")):
            return "is a broadcast or multicast address, not a controller"
        return None
    if host.startswith("[") or host.count(":") == 1:
        return f"has a port or brackets; expected the address only (RTDE uses port {RTDE_PORT})"
    if ":" in host:
        return "is not a valid IPv6 address"
    if re.fullmatch(r"[0-9.]+", host):
        return "is not a valid IPv4 address"
    name = host[:-1] if host.endswith(".") else host
    if len(name) > 253 or not all(_LABEL.match(label) for label in name.split(".")):
        return "is not a valid host name (letters, digits, '-' and '.' only)"
    return None


def resolve(host: str, timeout_s: float) -> set[str]:
    """The addresses `host` resolves to, canonical (`canonical_ip`; a literal: itself); raises
    TimeoutError when the lookup takes longer than `timeout_s`, OSError when it fails."""
    ip = parse_ip(host)
    if ip is not None:
        return {str(ip)}
    result: dict = {}

    def lookup():
        try:
            result["infos"] = socket.getaddrinfo(host, RTDE_PORT, type=socket.SOCK_STREAM)
        except OSError as exc:  # socket.gaierror included
            result["error"] = exc

    t = threading.Thread(target=lookup, name=f"resolve {host}", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise TimeoutError(host)
    if "error" in result:
        raise result["error"]
    return {str(canonical_ip(ipaddress.ip_address(info[4][0].split("%", 1)[0]))) for info in result["infos"]}
